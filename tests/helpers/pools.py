"""Stand-in pools for the distributed classes of blochmap.workers, without MPI."""


class SingleRankPool:
    """A pool without workers: the distributed models on one rank (the coordinator alone)."""

    size = 1
    workers = range(0)

    def new_model_id(self) -> int:
        return 1

    def deliver(self) -> None:
        pass

    def sum(self, values):
        """The collective sum over the one rank: the values themselves."""
        return values.copy()
