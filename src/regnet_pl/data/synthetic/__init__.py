"""Synthetic street drives in the KITTI raw layout: the embedded default data set.

``generate(out_dir, drives, frames, seed)`` (or ``regnet synth``) ray-casts procedural streets into
camera-2 images, HDL-64E-like scans and OXTS packets that ``pykitti.raw`` and
:class:`~regnet_pl.data.kitti.KittiRawDrive` read unchanged. See :mod:`.writer` for the layout.
"""

from regnet_pl.data.synthetic.drive import RIGS, Drive, DriveSpec
from regnet_pl.data.synthetic.lidar import BEAM_ELEVATIONS_DEG, MAX_RANGE_M
from regnet_pl.data.synthetic.rig import Rig, kitti_rig, random_rig
from regnet_pl.data.synthetic.writer import drive_location, generate

__all__ = [
    "BEAM_ELEVATIONS_DEG",
    "MAX_RANGE_M",
    "RIGS",
    "Drive",
    "DriveSpec",
    "Rig",
    "drive_location",
    "generate",
    "kitti_rig",
    "random_rig",
]
