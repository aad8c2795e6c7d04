"""Experience: the cumulative store of whole episodes the model is fit on (docs/paper-and-code.md §1, §4)."""

from .store import TrajectoryStore

__all__ = ["TrajectoryStore"]
