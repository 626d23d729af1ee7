"""Cut the real IMU export samples of data/imu from their public repositories (licences in data/NOTICE):

- from Allwillcome/XsensDot2Mtw4OpenSense (MIT): ydt_D4CA6EF17197_20210830_170505.csv, a Movella (Xsens) DOT
  offline-mode export (firmware 1.6.0, 120 Hz, Acc and Gyr), its header and first 600 samples (5 s), and
  LFemur_20210820_202113_831.csv, a DOT real-time export with FreeAcc (gravity removed) only, whole;
- from opensim-org/opensim-core (Apache-2.0): MT_012005D6_031-000_00B421AF.txt and ..._00B4227B.txt, two
  Xsens MTw sensors of one MT Manager recording (100 Hz, Acc, Gyr, Mag, orientation), the header and the
  first 500 samples (5 s) of each.

The lines are copied byte for byte (line endings included); nothing is re-formatted.

    git clone --bare https://github.com/Allwillcome/XsensDot2Mtw4OpenSense DOT_MIRROR
    git clone --bare https://github.com/opensim-org/opensim-core OPENSIM_MIRROR
    python data/imu/build_imu_samples.py --dot DOT_MIRROR --opensim OPENSIM_MIRROR --out data/imu
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

DOT_OFFLINE = "45204e4372502f28c3d88dbca7322e59120ed157"  # the offline files, removed by the next commit
DOT_REALTIME = "240fcac112536f502063b1f3a1926fddc102259c"
OPENSIM = "0435b081dc383498e217f92ca63bb97616145c14"
XSENS_DIR = "OpenSim/Tests/shared/IMUData/Xsens/"
FILES = {  # name: (source, commit, path, samples kept after the column row, or None: all)
    "ydt_D4CA6EF17197_20210830_170505.csv": ("dot", DOT_OFFLINE, "ydt_D4CA6EF17197_20210830_170505.csv", 600),
    "LFemur_20210820_202113_831.csv": ("dot", DOT_REALTIME,
                                       "Original_XsensDot_Data_Realtime/LFemur_20210820_202113_831.csv", None),
    "MT_012005D6_031-000_00B421AF.txt": ("opensim", OPENSIM, XSENS_DIR + "MT_012005D6_031-000_00B421AF.txt", 500),
    "MT_012005D6_031-000_00B4227B.txt": ("opensim", OPENSIM, XSENS_DIR + "MT_012005D6_031-000_00B4227B.txt", 500),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dot", type=Path, required=True,
                        help="a bare git clone of Allwillcome/XsensDot2Mtw4OpenSense")
    parser.add_argument("--opensim", type=Path, required=True, help="a bare git clone of opensim-org/opensim-core")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent)
    args = parser.parse_args()
    mirrors = {"dot": args.dot, "opensim": args.opensim}
    for name, (source, commit, path, samples) in FILES.items():
        data = subprocess.run(["git", f"--git-dir={mirrors[source]}", "show", f"{commit}:{path}"],
                              check=True, capture_output=True).stdout
        if samples is not None:
            lines = data.splitlines(keepends=True)
            header = next(i for i, line in enumerate(lines) if line.startswith(b"PacketCounter"))
            data = b"".join(lines[:header + 1 + samples])
        (args.out / name).write_bytes(data)


if __name__ == "__main__":
    main()
