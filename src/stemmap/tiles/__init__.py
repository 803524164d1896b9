"""Tiled processing on Dask for surveys larger than one machine's memory.

The survey (one or many LAS/LAZ/COPC files in one frame) is cut into square tiles with
buffers (:mod:`.layout`); each tile reads only the blocks of the files near it
(:mod:`.source`); the work of each tile runs on dask.distributed workers (:mod:`.work`), a
LocalCluster by default or any scheduler given; finished tiles are kept in the output folder
(:mod:`.state`), so a stopped run resumes where it stopped; :mod:`.run` composes them.

What makes the tiled result the untiled one: the ground is fitted once, on the client, to
the same coordinate-hashed subset of points an untiled run fits it to, and the stem
detection's sizes come from the same hashed columns (:mod:`..sampling`); voxel grids, random
streams and point orders are keyed by position, not by a tile's extent or a list index; and
each stem belongs to the tile whose core holds its centre.
"""
from .run import inventory_tiled

__all__ = ["inventory_tiled"]
