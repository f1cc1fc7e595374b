"""``teleassist import``: demonstrations from a ROS recording, written as teleassist files and optionally uploaded.

    teleassist import RECORDING --space pose --tool T --frame surface=F [--parent world] [--start S] [--end S]
        [--rate HZ] [--split-gap S] --out DIR [--upload URL --token-env VAR]

The library does the work (:func:`teleassist.recordings.demonstrations_from_recording`); docs/ros2.md has the rules.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import httpx

from teleassist.demonstration_io import demonstration_to_json
from teleassist.demonstrations import check_frame_name
from teleassist.recordings import RecordingError, demonstrations_from_recording

logger = logging.getLogger("teleassist.import")

EXIT_USAGE = 2  # bad arguments or a recording that gives no demonstrations
EXIT_UPLOAD = 4  # written, but the upload failed


def _frame(text: str) -> tuple[str, str]:
    name, sep, source = text.partition("=")
    if not sep or not source:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=SOURCE, e.g. surface=/surface_pose")
    try:
        return check_frame_name(name, "--frame"), source
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleassist import", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", help="a ROS 1 .bag, a rosbag2 folder (sqlite3 or MCAP storage) or a .mcap file")
    p.add_argument("--space", choices=("pose", "planar"), default="pose")
    p.add_argument("--tool", required=True,
                   help="the tool's pose: a PoseStamped / TransformStamped topic or a tf frame")
    p.add_argument("--frame", action="append", type=_frame, required=True, metavar="NAME=SOURCE",
                   help="a task frame and its topic or tf frame (repeatable)")
    p.add_argument("--parent", default="world", help="the frame every pose is expressed in (default world)")
    p.add_argument("--start", type=float, default=None, help="s from the tool's first stamp")
    p.add_argument("--end", type=float, default=None, help="s from the tool's first stamp")
    p.add_argument("--rate", type=float, default=None, help="resample at this rate in Hz (default: the tool's stamps)")
    p.add_argument("--split-gap", type=float, default=0.5, help="a longer gap (s) ends a demonstration")
    p.add_argument("--name", default="", help="prefix of the demonstrations' names (default: the file name)")
    p.add_argument("--out", required=True, help="folder for the demonstration files (.json)")
    p.add_argument("--upload", default=None, metavar="URL", help="model-training's base URL, e.g. http://host:8000")
    p.add_argument("--token-env", default="TELEASSIST_API_TOKEN", metavar="VAR",
                   help="environment variable holding the REST token (default TELEASSIST_API_TOKEN)")
    return p


def run(argv: list[str]) -> int:
    """Parse ``argv``, import the recording, write one JSON file per demonstration, upload them if asked."""
    args = parser().parse_args(argv)
    token = None
    if args.upload:
        token = os.environ.get(args.token_env)
        if not token:
            logger.error("--upload needs the REST token in $%s (set it, or name another variable with --token-env)",
                         args.token_env)
            return EXIT_USAGE
    try:
        demos = demonstrations_from_recording(
            args.recording, args.space, tool=args.tool, frames=dict(args.frame), parent=args.parent,
            start=args.start, end=args.end, rate_hz=args.rate, split_gap_s=args.split_gap, name=args.name)
    except RecordingError as exc:
        logger.error("%s", exc)
        return EXIT_USAGE
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    documents = []
    for demo in demos:
        document = demonstration_to_json(demo)
        path = out / f"{demo.name}.json"
        partial = path.with_name(path.name + ".partial")
        partial.write_bytes(document)
        partial.replace(path)  # atomic: a reader never sees half a file
        documents.append(document)
        logger.info("%s: %d samples, %.3f s", path, demo.n_samples, demo.duration)
    if args.upload:
        return _upload(args.upload, token, documents)
    return 0


def _upload(url: str, token: str, documents: list[bytes]) -> int:
    headers = {"Content-Type": "application/json", "Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=30.0) as client:
        for i, document in enumerate(documents):
            try:
                response = client.post("/api/v1/demonstrations", content=document)
            except httpx.HTTPError as exc:
                logger.error("upload of demonstration %d to %s failed: %s", i, url, exc)
                return EXIT_UPLOAD
            if response.status_code != 201:
                logger.error("upload of demonstration %d refused: HTTP %d %s", i, response.status_code,
                             response.text[:500])
                return EXIT_UPLOAD
    logger.info("uploaded %d demonstrations to %s", len(documents), url)
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    sys.exit(run(sys.argv[1:]))
