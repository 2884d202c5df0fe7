"""``delayshield/UnicycleObstacle-v0``: the paper's unicycle (eq. 22) and the unit disc."""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from .._tracing import as_vector
from ..classk import ClassKFunction
from ..errors import InvalidInputError
from ..systems import unicycle
from .action_maps import ActionMap, AffineActionMap, IdentityActionMap

__all__ = ["UnicycleObstacleEnv"]


class UnicycleObstacleEnv(gymnasium.Env[NDArray[np.float64], Any]):
    """The paper's Section 5 example as a Gymnasium environment.

    A unicycle at constant speed (eq. 22, state ``(x, y, heading)``, input: turn rate)
    starts left of the unit disc and should drive along the x-axis; the disc is unsafe.

    * **Observation**: the state ``(x, y, theta)`` (unbounded, of type ``dtype``).
    * **Action**: by default a normalised ``Box(-1, 1, (1,), float32)`` (what RL libraries
      expect; Stable-Baselines3 warns about other bounds), the turn rate
      ``max_turn_rate * action`` (``action_map``, an
      :class:`~delayshield.gym.action_maps.AffineActionMap` the shield wrappers read);
      ``action_space="physical"`` gives the turn rate itself in
      ``[-max_turn_rate, max_turn_rate]``. With ``n_actions``: one of ``n_actions``
      evenly spaced turn rates in that range (``Discrete``; ``action_inputs`` maps
      indices to inputs). The default bound ``pi/T`` lets one step turn by any angle, so
      it does not restrict the permissive set; a lower bound does (the shield may then
      find no permissive input close to the disc: ``ShieldInfeasible``).
    * **Reward**: ``1 - min(|y|, 1)`` after each step: 1 on the x-axis.
    * **Info**: ``"h"``, the barrier value ``x^2 + y^2 - 1`` of the new state, and
      ``"cost"``, 1.0 when inside the disc (``h < 0``) else 0.0; with a ``dtype`` other
      than float64 also ``"state"``, the exact float64 state (the shield reads it: a
      rounded observation is not the state it certifies at).
    * **Dynamics**: always in float64 (the model's); a ``float32`` action is applied as
      its exact float64 value.
    * **Episode**: never terminates; the registered id truncates after 400 steps.
    * **Start**: the paper's ``(-5.5, 0.5, 0)`` with ``y`` drawn from ``U(-0.8, 0.8)`` and
      ``theta`` from ``U(-0.2, 0.2)``; ``reset(options={"x0": ...})`` sets it exactly.

    Attributes
    ----------
    system : DiscreteSystem
        The model (eq. 22) with the action bounds as input bounds.
    barrier : HighOrderCBF
        ``h = x^2 + y^2 - 1`` with the alphas given (the paper's ``0.5 l`` by default).
    action_inputs : (N, 1) ndarray or None
        The turn rate of each discrete action (None for the continuous action space).
    max_turn_rate : float
        The input bound in use.
    action_map : ActionMap
        How a ``Box`` action maps to the turn rate (identity for ``"physical"``).

    Parameters
    ----------
    render_mode : {None, "rgb_array"}
        ``"rgb_array"`` renders the scene as an image (Matplotlib, Agg).
    n_actions : int, optional
        Number of discrete actions (at least 2); default: continuous actions.
    T : float
        Sampling period.
    alphas : sequence
        The barrier's class-K functions (gains or :class:`~delayshield.ClassKFunction`).
    max_turn_rate : float, optional
        The input bound ``|u| <= max_turn_rate`` (positive); default ``pi/T``.
    dtype : {numpy.float32, numpy.float64}
        Type of the observation and (``Box``) action spaces (default float32; the
        dynamics run in float64 and ``info["state"]`` has the exact state).
    action_space : {"normalized", "physical"}
        ``Box`` actions in ``[-1, 1]`` (default) or the turn rate itself.

    .. versionchanged:: 0.3.0
       The default action space is ``Box(-1, 1, (1,), float32)``; it was the physical
       ``Box(-pi/T, pi/T, (1,), float64)``, now ``action_space="physical",
       dtype=numpy.float64``.

    Notes
    -----
    The env pickles and deep-copies (mid-episode too: state and random generator are
    kept); a rendering figure is dropped and drawn again. Unpickling runs code, as any
    pickle can: only unpickle data from a source you trust.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}  # noqa: RUF012

    def __init__(
        self,
        render_mode: str | None = None,
        n_actions: int | None = None,
        T: float = unicycle.T,
        alphas: tuple[float | ClassKFunction, ...] = unicycle.ALPHAS,
        max_turn_rate: float | None = None,
        dtype: Any = np.float32,
        action_space: str = "normalized",
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidInputError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        if isinstance(T, bool) or not isinstance(T, (int, float)) or not (
                math.isfinite(T) and T > 0):
            raise InvalidInputError(f"T must be a positive finite number, got {T!r}")
        self.T = float(T)
        if max_turn_rate is None:
            limit = math.pi / self.T
        elif isinstance(max_turn_rate, bool) or not isinstance(
                max_turn_rate, (int, float, np.floating)) or not (
                math.isfinite(max_turn_rate) and max_turn_rate > 0):
            raise InvalidInputError(
                f"max_turn_rate must be a positive finite number, got {max_turn_rate!r}")
        else:
            limit = float(max_turn_rate)
        try:
            self.dtype = np.dtype(dtype)
        except TypeError:
            raise InvalidInputError(f"dtype must be float64 or float32, got {dtype!r}") from None
        if self.dtype not in (np.float64, np.float32):
            raise InvalidInputError(f"dtype must be float64 or float32, got {dtype!r}")
        if action_space not in ("normalized", "physical"):
            raise InvalidInputError(
                f"action_space must be 'normalized' or 'physical', got {action_space!r}")
        normalized = action_space == "normalized" and n_actions is None
        if self.dtype != np.float64 and not normalized:
            # the largest representable bound inside the model's: every action is an input
            bound = self.dtype.type(limit)
            if float(bound) > limit:
                bound = np.nextafter(bound, self.dtype.type(0))
            limit = float(bound)
        # for float32: the largest float32 not above the bound asked
        self.max_turn_rate = limit
        self.system = unicycle.make_system(T=self.T, max_turn_rate=limit)
        self.barrier = unicycle.make_barrier(self.system, alphas)
        self.action_inputs: NDArray[np.float64] | None = None
        self.action_space: spaces.Space[Any]
        self.action_map: ActionMap = (AffineActionMap((limit,), (0.0,)) if normalized
                                      else IdentityActionMap())
        if normalized:
            self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=self.dtype)
        elif n_actions is None:
            self.action_space = spaces.Box(-limit, limit, shape=(1,), dtype=self.dtype)
        else:
            if isinstance(n_actions, bool) or not isinstance(n_actions, (int, np.integer)) or (
                n_actions < 2
            ):
                raise InvalidInputError(f"n_actions must be an integer >= 2, got {n_actions!r}")
            self.action_space = spaces.Discrete(int(n_actions))
            self.action_inputs = np.linspace(-limit, limit, int(n_actions)).reshape(-1, 1)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=self.dtype)
        self.state = unicycle.X0.copy()
        self._figure: Any = None

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Start an episode (``options={"x0": [x, y, theta]}`` fixes the initial state)."""
        super().reset(seed=seed)
        if options is not None and options.get("x0") is not None:
            self.state = as_vector(options["x0"], 3, "options['x0']")
        else:
            self.state = np.array([unicycle.X0[0], self.np_random.uniform(-0.8, 0.8),
                                   self.np_random.uniform(-0.2, 0.2)])
        return self._observation(), self._info()

    def _observation(self) -> NDArray[Any]:
        return self.state.astype(self.dtype)

    def input_of(self, action: Any) -> NDArray[np.float64]:
        """The turn rate (as a ``(1,)`` array) that ``action`` stands for."""
        if self.action_inputs is not None:
            if isinstance(action, np.ndarray) and action.shape == () and np.issubdtype(
                    action.dtype, np.integer):
                action = int(action.item())
            if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not (
                0 <= int(action) < self.action_inputs.shape[0]
            ):
                raise InvalidInputError(f"action must be an index of {self.action_space}, "
                                        f"got {action!r}")
            return self.action_inputs[int(action)].copy()
        return np.asarray(self.action_map.to_input(as_vector(action, 1, "action")),
                          dtype=float)

    def step(
        self, action: Any
    ) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        """Apply ``action`` for one period."""
        u = self.input_of(action)
        self.state = self.system.step(self.state, u)
        reward = 1.0 - min(abs(float(self.state[1])), 1.0)
        return self._observation(), reward, False, False, self._info()

    def _info(self) -> dict[str, Any]:
        h = float(unicycle.h(self.state))
        info: dict[str, Any] = {"h": h, "cost": 1.0 if h < 0 else 0.0}
        if self.dtype != np.float64:
            info["state"] = self.state.copy()
        return info

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_figure"] = None  # Matplotlib artists: drawn again on the next render()
        return state

    def render(self) -> NDArray[np.uint8] | None:
        """An RGB image of the scene (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        if self._figure is None:
            fig = Figure(figsize=(4, 3), dpi=80)
            FigureCanvasAgg(fig)
            ax = fig.add_subplot()
            ax.add_patch(Circle((0, 0), 1.0, color="tab:red", alpha=0.4))
            ax.axhline(0.0, color="0.6", lw=0.8)
            ax.set_xlim(-7, 5)
            ax.set_ylim(-3, 3)
            ax.set_aspect("equal")
            (marker,) = ax.plot([], [], "o", color="tab:blue")
            arrow = ax.quiver([0], [0], [1], [0], color="tab:blue", scale=12)
            self._figure = (fig, marker, arrow)
        fig, marker, arrow = self._figure
        x, y, th = self.state
        marker.set_data([x], [y])
        arrow.set_offsets([[x, y]])
        arrow.set_UVC([math.cos(th)], [math.sin(th)])
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        """Release the rendering figure."""
        self._figure = None
