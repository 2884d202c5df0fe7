import numpy as np

from delayshield.systems import unicycle

system = unicycle.make_system()        # eq. 22 with T = 0.05, V = 1
cbf = unicycle.make_barrier(system)    # h = x^2 + y^2 - 1, alpha_j(l) = 0.5 l
print(cbf.relative_degree)             # 2

# eq. 23 and eq. 24 against the generic construction of eq. 3
s, u = np.array([-1.2, 0.3, 0.1]), 2.0                 # y + T sin(theta) >= 0
print(np.isclose(cbf.psi(1, s), unicycle.paper_psi1(s)))           # True
print(np.isclose(cbf.psi(2, s, [u]), unicycle.paper_psi2(s, u)))   # True

s_below = np.array([-1.2, -0.3, 0.1])                  # y + T sin(theta) < 0
print(np.isclose(cbf.psi(2, s_below, [u]), unicycle.paper_psi2(s_below, u)))  # False

# emptiness of K(x) for psi_2 = c + A sin(T u + theta + phi): empty iff c + A < 0
far = np.array([-3.0, 0.0, 0.0])
c, A, _ = unicycle.paper_psi2_terms(far)
print(c + A < 0, abs(c) > A)           # False True: the printed test calls K empty
turn_rates = np.linspace(-np.pi / unicycle.T, np.pi / unicycle.T, 201)
# True: every input is permissive
print(min(cbf.psi(2, far, [v]) for v in turn_rates) > 0)
