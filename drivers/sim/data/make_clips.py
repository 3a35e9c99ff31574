"""Regenerate the compact clips shipped here from ../shared/data/mocap/cmu (developer tool).

Keeps the joints the rig uses (spine, neck, head, arms, hands with their thumb and middle finger
base, legs) and 3 decimals; gzip. Usage: python drivers/sim/data/make_clips.py [SHARED_CMU_DIR]
The data used in this project was obtained from mocap.cs.cmu.edu. The database was created with
funding from NSF EIA-0196217.
"""

from __future__ import annotations

import gzip
import sys
from pathlib import Path

from drivers.sim import bvh, motion

CLIPS = {
    "cmu_02_10_wash_self.bvh.gz": "cmu_02_10_wash_self_ccrig60.bvh",
    "cmu_02_05_punch_strike.bvh.gz": "cmu_02_05_punch_strike_ccrig60.bvh",
}


def main() -> None:
    src = Path(sys.argv[1] if len(sys.argv) > 1 else "../shared/data/mocap/cmu")
    here = Path(__file__).parent
    for out, name in CLIPS.items():
        clip = bvh.load(src / name)
        jm = motion.map_joints(clip)
        keep = [i for i in jm.index.values() if i is not None]
        for side in ("left", "right"):
            keep += [k for k in clip.children(jm[f"{side}_hand"])
                     if "mid1" in clip.joints[k].name.lower()
                     or "finger" in clip.joints[k].name.lower()]
        neck = jm.get("neck")
        if neck is not None:
            keep.append(neck)
        text = bvh.subset(clip, keep)
        (here / out).write_bytes(gzip.compress(text.encode(), 9, mtime=0))
        print(out, (here / out).stat().st_size, "bytes")


if __name__ == "__main__":
    main()
