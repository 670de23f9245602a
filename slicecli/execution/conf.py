"""The executor settings (:class:`ExecConf`) and the one mapping from a stage's flat settings."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from slicecli.errors import SlicecliError

EXECUTORS = ("local", "ray")

#: A stage's flat execution settings (the CLI's ``--executor``, ``--workers``, ``--ray-address``,
#: ``--gpus-per-worker``; the ``[localize]`` / ``[retrieve]`` keys of a recipe) -> the
#: :class:`ExecConf` field each one sets. The one place ``ray_address`` meets ``address`` (the
#: name in ExecConf and in a recipe's ``[execution]`` table).
STAGE_SETTINGS = {"executor": "executor", "workers": "workers", "ray_address": "address",
                  "gpus_per_worker": "gpus_per_worker"}


@dataclass
class ExecConf:
    """How a stage's chunks are run.

    executor:        local | ray
    workers:         worker processes (local) or actors (ray); 1 = this process (local)
    address:         ray only: a running cluster to join (``auto`` or ``HOST:PORT``); None = start
                     a local Ray with ``workers`` CPUs for this run
    gpus_per_worker: ray only: GPUs each actor reserves (``num_gpus``; fractions share a GPU)
    retries:         ray only: how often one chunk is retried after its actor died
    """

    executor: str = "local"
    workers: int = 1
    address: str | None = None
    gpus_per_worker: float = 0.0
    retries: int = 3

    def __post_init__(self):
        if self.executor not in EXECUTORS:
            raise SlicecliError(f"unknown executor {self.executor!r}; choose one of {', '.join(EXECUTORS)}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise SlicecliError(f"workers must be an integer >= 1, got {self.workers!r}")
        if isinstance(self.gpus_per_worker, bool) or not isinstance(self.gpus_per_worker, (int, float)) \
                or not self.gpus_per_worker >= 0:
            raise SlicecliError(f"gpus_per_worker must be a number >= 0, got {self.gpus_per_worker!r}")
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) or self.retries < 0:
            raise SlicecliError(f"retries must be an integer >= 0, got {self.retries!r}")
        if self.executor == "local" and (self.address or self.gpus_per_worker):
            raise SlicecliError("address and gpus_per_worker need the ray executor (--executor ray)")

    @classmethod
    def from_dict(cls, d: dict | None, what: str = "execution") -> "ExecConf":
        from slicecli.config import check_keys

        return cls(**check_keys(cls, d, what))

    @classmethod
    def from_stage_settings(cls, d: dict) -> "ExecConf":
        """The conf of a stage's flat settings ``d`` (names of :data:`STAGE_SETTINGS`; other keys
        are not looked at, missing ones take the defaults)."""
        return cls(**{f: d[k] for k, f in STAGE_SETTINGS.items() if k in d})

    def stage_settings(self) -> dict:
        """The flat settings of :data:`STAGE_SETTINGS` (``ray_address``, not ``address``)."""
        return {k: getattr(self, f) for k, f in STAGE_SETTINGS.items()}

    def to_dict(self) -> dict:
        return asdict(self)
