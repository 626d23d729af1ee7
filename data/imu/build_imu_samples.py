"""Cut the real IMU export samples of data/imu from Allwillcome/XsensDot2Mtw4OpenSense (MIT, data/NOTICE):

- ydt_D4CA6EF17197_20210830_170505.csv: a Movella (Xsens) DOT offline-mode export (firmware 1.6.0, 120 Hz,
  Acc and Gyr), its header lines as exported and its first 600 samples (5 s);
- LFemur_20210820_202113_831.csv: a DOT real-time export with FreeAcc (gravity removed) only, as exported.

The lines are copied byte for byte (line endings included); nothing is re-formatted.

    git clone --bare https://github.com/Allwillcome/XsensDot2Mtw4OpenSense MIRROR
    python data/imu/build_imu_samples.py MIRROR --out data/imu
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

COMMITS = {"offline": "45204e4372502f28c3d88dbca7322e59120ed157",  # the offline files, removed by the next commit
           "realtime": "240fcac112536f502063b1f3a1926fddc102259c"}
FILES = {"ydt_D4CA6EF17197_20210830_170505.csv": ("offline", "ydt_D4CA6EF17197_20210830_170505.csv", 600),
         "LFemur_20210820_202113_831.csv": ("realtime", "Original_XsensDot_Data_Realtime/LFemur_20210820_202113_831.csv",
                                            None)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mirror", type=Path, help="a bare git clone of Allwillcome/XsensDot2Mtw4OpenSense")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent)
    args = parser.parse_args()
    for name, (commit, path, samples) in FILES.items():
        data = subprocess.run(["git", f"--git-dir={args.mirror}", "show", f"{COMMITS[commit]}:{path}"],
                              check=True, capture_output=True).stdout
        if samples is not None:
            lines = data.splitlines(keepends=True)
            header = next(i for i, line in enumerate(lines) if line.startswith(b"PacketCounter,"))
            data = b"".join(lines[:header + 1 + samples])
        (args.out / name).write_bytes(data)


if __name__ == "__main__":
    main()
