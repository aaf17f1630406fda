#!/usr/bin/env python3
"""Prints the robot poses of a running sgloc pipeline, one JSON line per frame.

Another robot process reads `RobotPose` (msgs/include/sgloc_msgs.h) straight from shared
memory with iceoryx2's Python bindings; nothing is copied through sgloc.

    pip install iceoryx2==0.10.0
    python3 examples/robot_pose_subscriber.py RUN_ID [--topic sgloc/robot/pose] [--count N]

RUN_ID is the id `sgloc run` prints (or gave with --run-id): each run lives under its own
iceoryx2 prefix. The script ends at the pipeline's end of stream, after --count poses, or on
Ctrl-C.
"""

import argparse
import ctypes
import json
import sys
import time

import iceoryx2 as iox2

FRAME_FLAG_END_OF_STREAM = 1
POSE_SOURCES = {0: "none", 1: "vision", 2: "vision+kinematics", 3: "kinematics_only"}


class PoseClaw(ctypes.Structure):
    """SglocPoseClaw."""

    _fields_ = [
        ("claw", ctypes.c_uint32),
        ("claw_flags", ctypes.c_uint32),
        ("tube_row", ctypes.c_int32),
        ("tube_col", ctypes.c_int32),
        ("x_mm", ctypes.c_double),
        ("y_mm", ctypes.c_double),
    ]


class GuideTube(ctypes.Structure):
    """SglocGuideTube."""

    _fields_ = [
        ("tube_row", ctypes.c_int32),
        ("tube_col", ctypes.c_int32),
        ("x_mm", ctypes.c_double),
        ("y_mm", ctypes.c_double),
        ("misalignment_mm", ctypes.c_double),
    ]


class RobotPose(ctypes.Structure):
    """SglocRobotPose: the layout of msgs/src/lib.rs, checked by its size below."""

    _fields_ = [
        ("sequence", ctypes.c_uint64),
        ("capture_time_ns", ctypes.c_uint64),
        ("flags", ctypes.c_uint32),
        ("cycle", ctypes.c_uint32),
        ("pose_source", ctypes.c_uint32),
        ("vision_claws", ctypes.c_uint32),
        ("review_mask", ctypes.c_uint32),
        ("arm_inside_field", ctypes.c_uint32),
        ("guides_valid", ctypes.c_uint32),
        ("claw_count", ctypes.c_uint32),
        ("body_x_mm", ctypes.c_double),
        ("body_y_mm", ctypes.c_double),
        ("body_heading_rad", ctypes.c_double),
        ("fit_rms_mm", ctypes.c_double),
        ("claws", PoseClaw * 4),
        ("guides", GuideTube * 2),
    ]

    @staticmethod
    def type_name() -> str:
        """The versioned type name iceoryx2 matches against the Rust publisher's."""
        return "sgloc/RobotPose/v1"


assert ctypes.sizeof(RobotPose) == 48 + 32 + 32 * 4 + 64


class SampleStamp(ctypes.Structure):
    """SglocSampleStamp: the user header of every sgloc message topic."""

    _fields_ = [("published_ns", ctypes.c_uint64)]  # CLOCK_MONOTONIC, as time.monotonic_ns()

    @staticmethod
    def type_name() -> str:
        return "sgloc/SampleStamp/v1"


def as_dict(p: RobotPose, age_us: float) -> dict:
    """A pose as plain JSON values; `age_us`: from its publication to this read."""
    return {
        "sequence": p.sequence,
        "age_us": round(age_us, 1),
        "capture_time_ns": p.capture_time_ns,
        "cycle": p.cycle,
        "pose_source": POSE_SOURCES.get(p.pose_source, p.pose_source),
        "vision_claws": p.vision_claws,
        "review_mask": p.review_mask,
        "body_mm": [p.body_x_mm, p.body_y_mm],
        "heading_rad": p.body_heading_rad,
        "fit_rms_mm": p.fit_rms_mm,
        "claws": [
            {"claw": c.claw, "tube": [c.tube_row, c.tube_col], "xy_mm": [c.x_mm, c.y_mm], "flags": c.claw_flags}
            for c in p.claws[: min(p.claw_count, 4)]
        ],
        "guide_tubes": [[g.tube_row, g.tube_col] for g in p.guides] if p.guides_valid else None,
        "guide_misalignment_mm": [g.misalignment_mm for g in p.guides],
        "arm_inside_field": bool(p.arm_inside_field),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_id")
    parser.add_argument("--topic", default="sgloc/robot/pose")
    parser.add_argument("--count", type=int, default=0, help="stop after this many poses (0: at end of stream)")
    parser.add_argument("--wait", type=float, default=30.0, help="seconds to wait for the pipeline's topic")
    args = parser.parse_args()

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    config = iox2.config.default()
    # sgloc runs each pipeline under its own prefix (libs/runtime/src/ports.rs: run_config).
    config.global_cfg.prefix = iox2.FileName.new(f"sgloc_{args.run_id}_")
    node = iox2.NodeBuilder.new().config(config).create(iox2.ServiceType.Ipc)

    deadline = time.monotonic() + args.wait
    while True:
        try:
            service = node.service_builder(iox2.ServiceName.new(args.topic)).publish_subscribe(RobotPose).user_header(SampleStamp).open()
            break
        except iox2.PublishSubscribeOpenError as e:
            if time.monotonic() > deadline:
                print(f"no topic {args.topic} in run {args.run_id}: {e}", file=sys.stderr)
                return 1
            time.sleep(0.05)
    subscriber = service.subscriber_builder().create()

    seen = 0
    try:
        while True:
            sample = subscriber.receive()
            if sample is None:
                time.sleep(0.002)  # a robot process would wait on the topic's event service
                continue
            pose = sample.payload().contents
            age_us = (time.monotonic_ns() - sample.user_header().contents.published_ns) / 1000.0
            if pose.flags & FRAME_FLAG_END_OF_STREAM:
                return 0
            print(json.dumps(as_dict(pose, age_us)), flush=True)
            seen += 1
            if args.count and seen >= args.count:
                return 0
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
