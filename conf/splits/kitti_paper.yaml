# RegNet's KITTI raw split (Schneider et al. 2017, Sec. IV-A): train on every 2011_09_26 drive except
# 0005 and 0070 (paper: 14863 frames), validate on 0005 and 0070 (574 frames), test on another day,
# 2011_09_30 drive 0028 (5177 frames). Drives are the "sync" recordings of KITTI raw; 2011_09_26 has
# 45 of them plus drive 0119, a chessboard calibration recording, which is left out.
# `root` is the KITTI raw folder holding the date folders (<root>/2011_09_26/2011_09_26_drive_0001_sync/);
# a relative root is relative to the working directory; callers may override it.
root: data/kitti_raw
train:
  - date: "2011_09_26"
    drives: ["0001", "0002", "0009", "0011", "0013", "0014", "0015", "0017", "0018", "0019",
             "0020", "0022", "0023", "0027", "0028", "0029", "0032", "0035", "0036", "0039",
             "0046", "0048", "0051", "0052", "0056", "0057", "0059", "0060", "0061", "0064",
             "0079", "0084", "0086", "0087", "0091", "0093", "0095", "0096", "0101", "0104",
             "0106", "0113", "0117"]
val:
  - date: "2011_09_26"
    drives: ["0005", "0070"]
test:
  - date: "2011_09_30"
    drives: ["0028"]
