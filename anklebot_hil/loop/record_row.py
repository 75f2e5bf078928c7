"""The packer of one record row and the layout check it rests on (:meth:`Daemon.cycle` packs the whole
row in one ``struct.pack_into``, in RECORD_FIELDS order)."""

from __future__ import annotations

import struct

from anklebot_hil.core.record import COL
from anklebot_hil.observers.catalog import Catalog, current


def record_row(width: int, catalog: Catalog | None = None) -> struct.Struct:
    """The packer of one record row (float64 x ``width``), after checking the layout it assumes: the
    catalog's estimates are the paper's in RECORD_FIELDS' middle (six: three observers on two
    models), then every column after ``emcy_node`` (the other observers', in catalog order)."""
    cols = [COL[c] for c in (catalog or current()).columns()]
    head = COL["emcy_node"] + 1
    paper = list(range(COL["bv_nms_per_rad"] + 1, COL["true_theta_rad"]))
    if (
        len(paper) != 6
        or cols[:6] != paper
        or [COL["compute_s"], COL["emcy_code"]] != [head - 3, head - 2]
        or cols[6:] != list(range(head, width))
    ):
        raise RuntimeError(f"record layout {cols} (width {width}) is not the one Daemon.cycle packs")
    return struct.Struct(f"={width}d")
