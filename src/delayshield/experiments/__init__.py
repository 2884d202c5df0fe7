"""Reproductions and studies built on the core library."""

from .reproduction import Reproduction, reproduce, write_reproduction

__all__ = ["Reproduction", "reproduce", "write_reproduction"]
