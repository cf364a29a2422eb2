"""Reconstruction job: reconstruct, then write the maps file (and quick-looks) atomically.

Shared by ``blochmap reconstruct``, ``blochmap demo`` and the watched-folder service.  Under
MPI (more than one rank) the Bloch model and the Fourier normal FᴴF are distributed (workers/);
the coordinator (rank 0) does everything else.
"""
from __future__ import annotations

import sys

from service import io
from service.reconstruct import reconstruct


def write_result(path, result, config, raw) -> None:
    """Maps file with the contract's attributes."""
    attrs = {"config": config.to_dict(), "residual": [r.residual for r in result.reports],
             "time_per_step": [r.seconds for r in result.reports],
             "source": raw.source,
             "seconds": result.seconds}
    io.write_maps(path, result.maps, attrs)


def run_reconstruction(raw, config, output, b1_map=None, png=None, log=None, bloch_factory=None,
                       normal_factory=None):
    """Reconstruct ``raw`` and write ``output`` (and a PNG quick-look when asked).

    ``bloch_factory`` / ``normal_factory``: see :func:`service.reconstruct.reconstruct`
    (None: the single-process defaults).
    """
    log = log or (lambda message: print(message, file=sys.stderr))
    kwargs = {} if bloch_factory is None else {"bloch_factory": bloch_factory}
    result = reconstruct(raw, config, log=log, b1_map=b1_map, normal_factory=normal_factory,
                         **kwargs)
    write_result(output, result, config, raw)
    log(f"wrote {output} ({result.seconds:.1f} s)")
    if png:
        from service.quicklook import write_quicklook

        write_quicklook(png, result.maps)
        log(f"wrote {png}")
    return result

