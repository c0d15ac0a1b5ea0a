"""``nrio-import FORMAT SRC DST``: convert a dataset's original files to the generic format.

Formats: ``planar-cuhksz`` (the CUHK-SZ planar dataset's folder: one sequence per track) and
``rosbag`` (a ROS 1 ``.bag`` or a ROS 2 bag folder / ``.db3`` / ``.mcap``: one sequence
``DST/<bag stem>/``, read through ``--mapping``; docs/data_format.md, "ROS bags").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

IMPORTERS = {
    "planar-cuhksz": "nrio.data.importers.planar_cuhksz",
    "rosbag": "nrio.data.importers.rosbag",
}
MAPPINGS = Path(__file__).resolve().parents[1] / "resources" / "rosbag_mappings"
# Options that only some formats take: option -> the formats that take it.
FORMAT_OPTIONS = {
    "mapping": ("rosbag",),
    "anchors": ("rosbag",),
    "groundtruth": ("rosbag",),
    "imu": ("rosbag",),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="nrio-import",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("format", choices=sorted(IMPORTERS), help="the dataset's original format")
    parser.add_argument("src", help="folder of the original dataset, or the bag (rosbag)")
    parser.add_argument("dst", help="output folder (one sequence directory per track, or per bag)")
    parser.add_argument("--no-compress", action="store_true", help="write plain .csv, not .csv.gz")
    parser.add_argument(
        "--mapping",
        help="rosbag: a shipped mapping's name "
        f"({', '.join(sorted(p.stem for p in MAPPINGS.glob('*.yaml')))}) or a mapping YAML file",
    )
    parser.add_argument(
        "--anchors", help="rosbag: anchor positions (YAML id: [x, y, z] or CSV anchor_id,x,y,z)"
    )
    parser.add_argument("--groundtruth", help="rosbag: a ground-truth topic or a TUM file")
    parser.add_argument("--imu", help="rosbag: the sensor_msgs/Imu topic")
    args = parser.parse_args(argv)
    import importlib

    from nrio.data.errors import DataFormatError

    kwargs = {}
    for opt, formats in FORMAT_OPTIONS.items():
        value = getattr(args, opt)
        if value is None:
            continue
        if args.format not in formats:
            parser.error(f"--{opt} applies to format(s) {', '.join(formats)} only")
        kwargs[opt] = value
    if args.format == "rosbag" and args.mapping is None:
        parser.error("format rosbag needs --mapping NAME_OR_PATH")
    try:
        module = importlib.import_module(IMPORTERS[args.format])
        paths = module.import_dataset(args.src, args.dst, compress=not args.no_compress, **kwargs)
    except (DataFormatError, ImportError) as e:  # bad input, or a format's optional dependency
        print(f"nrio-import: error: {e}", file=sys.stderr)
        return 2
    for p in paths:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
