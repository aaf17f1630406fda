#!/usr/bin/env python3
"""A robot controller written outside sgloc: plays a scenario's joint readings and gait events.

It publishes what a plant controller publishes, as msgs/include/sgloc_msgs.h lays it out:
`JointState` (sgloc/JointState/v3) at its own rate, stamped on its own clock when the encoders
are latched, and each `GaitEvent` (sgloc/GaitEvent/v2) as it happens, with iceoryx2's Python
bindings. It knows nothing of camera frames. The robot's motion comes from the scenario's truth
(`sgloc sim --truth-only`), played on the simulated world's clock: the file the capture's `sim:`
source writes when its first frame goes out (`<run>/sim_clock.json`), or the one `sgloc
serve-rtsp` writes for its stream.

    pip install iceoryx2==0.10.0
    python3 examples/controller.py --scenario scenarios/paper.toml --run-id RUN \
        [--world-clock recordings/RUN/sim_clock.json] [--rate 200] [--clock-offset-ms 0]

It exits, after the end of stream on both topics, once the session is over.
"""

import argparse
import ctypes
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

import iceoryx2 as iox2

FRAME_FLAG_END_OF_STREAM = 1
MAX_LEGS, MAX_LEG_JOINTS, ARM_JOINTS = 4, 3, 3
ENCODER_COUNTS_PER_TURN = 1 << 17
KINDS = {"cycle_started": 1, "leg_released": 2, "leg_anchored": 3, "cycle_complete": 4}


class JointState(ctypes.Structure):
    """SglocJointState: the layout of msgs/src/lib.rs, checked by its size below."""

    _fields_ = [
        ("sequence", ctypes.c_uint64),
        ("controller_time_ns", ctypes.c_uint64),
        ("flags", ctypes.c_uint32),
        ("leg_count", ctypes.c_uint32),
        ("joints_per_leg", ctypes.c_uint32),
        ("anchored_mask", ctypes.c_uint32),
        ("leg_encoder_counts", (ctypes.c_uint32 * MAX_LEG_JOINTS) * MAX_LEGS),
        ("arm_encoder_counts", ctypes.c_uint32 * ARM_JOINTS),
        ("gait_events_published", ctypes.c_uint32),
        ("leg_joints_rad", (ctypes.c_double * MAX_LEG_JOINTS) * MAX_LEGS),
        ("arm_joints_rad", ctypes.c_double * ARM_JOINTS),
    ]

    @staticmethod
    def type_name() -> str:
        return "sgloc/JointState/v3"


class GaitEvent(ctypes.Structure):
    """SglocGaitEvent."""

    _fields_ = [
        ("sequence", ctypes.c_uint64),
        ("controller_time_ns", ctypes.c_uint64),
        ("flags", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("cycle", ctypes.c_uint32),
        ("claw", ctypes.c_uint32),
        ("commanded_body_step_mm", ctypes.c_double * 2),
    ]

    @staticmethod
    def type_name() -> str:
        return "sgloc/GaitEvent/v2"


class SampleStamp(ctypes.Structure):
    """SglocSampleStamp: the user header of every sgloc message topic."""

    _fields_ = [("published_ns", ctypes.c_uint64)]  # CLOCK_MONOTONIC, as time.monotonic_ns()

    @staticmethod
    def type_name() -> str:
        return "sgloc/SampleStamp/v1"


assert ctypes.sizeof(JointState) == 8 * 2 + 4 * 4 + 4 * 12 + 4 * 3 + 4 + 8 * 12 + 8 * 3
assert ctypes.sizeof(GaitEvent) == 8 * 2 + 4 * 4 + 16


def encoder_counts(angle_rad: float) -> int:
    """What a 17-bit absolute encoder reads at `angle_rad` (nearest count)."""
    turn = (angle_rad / (2 * math.pi)) % 1.0
    return round(turn * ENCODER_COUNTS_PER_TURN) % ENCODER_COUNTS_PER_TURN


def decoded(counts: int) -> float:
    """The angle an encoder reading stands for, in (-pi, pi]."""
    rad = (counts % ENCODER_COUNTS_PER_TURN) / ENCODER_COUNTS_PER_TURN * 2 * math.pi
    return rad - 2 * math.pi if rad > math.pi else rad


class Topic:
    """A publisher of one sgloc topic with its wake-up event, as the Rust stages open them
    (libs/runtime/src/ports.rs and msgs CONTROLLER_QOS)."""

    def __init__(self, node, name: str, payload):
        service = (
            node.service_builder(iox2.ServiceName.new(name))
            .publish_subscribe(payload)
            .user_header(SampleStamp)
            .history_size(0)
            .subscriber_max_buffer_size(256)
            .max_publishers(2)
            .max_subscribers(8)
            .subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(True)
            .open_or_create()
        )
        self.publisher = service.publisher_builder().create()
        event = (
            node.service_builder(iox2.ServiceName.new(name + "/event"))
            .event()
            .max_notifiers(16)
            .max_listeners(16)
            .open_or_create()
        )
        self.notifier = event.notifier_builder().create()

    def send(self, value) -> None:
        sample = self.publisher.loan_uninit()
        sample.user_header().contents.published_ns = time.monotonic_ns()
        sample = sample.write_payload(value)
        sample.send()
        self.notifier.notify()


def truth_of(scenario: str, sgloc: str) -> tuple:
    """The scenario's per-frame truth and gait events, from `sgloc sim --truth-only`."""
    out = tempfile.mkdtemp(prefix="sgloc-controller-")
    try:
        subprocess.run([sgloc, "sim", "--scenario", scenario, "--out", out, "--truth-only"], check=True, stdout=subprocess.DEVNULL)
        with open(os.path.join(out, "truth.jsonl")) as f:
            frames = [json.loads(line) for line in f if line.strip()]
        with open(os.path.join(out, "events.jsonl")) as f:
            events = [json.loads(line) for line in f if line.strip()]
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return frames, events


def wait_for(path: str, seconds: float) -> dict:
    deadline = time.monotonic() + seconds
    while not os.path.exists(path):
        if time.monotonic() > deadline:
            raise SystemExit(f"the simulated world did not start: no {path} within {seconds:.0f} s")
        time.sleep(0.01)
    for _ in range(100):
        try:
            with open(path) as f:
                return json.load(f)
        except (json.JSONDecodeError, OSError):
            time.sleep(0.01)  # being written
    raise SystemExit(f"{path}: not a world clock")


def reading(frames: list, world: dict, now_ns: int) -> JointState:
    """The robot at host time `now_ns`: joints between the two frames around it, the claws
    anchored as the events half way between them leave them."""
    n = len(frames)
    at = (now_ns - world["epoch_ns"]) / world["period_ns"]
    total = world["frames_per_play"] * max(world["plays"], 1)
    if at >= total - 1:
        i, w = n - 1, 0.0
    else:
        in_play = max(at, 0.0) % n
        i, w = int(in_play), in_play - int(in_play)
    a, b = frames[i], frames[min(i + 1, n - 1)]
    anchored_from = b if (w >= 0.5 and i + 1 < n) else a
    j = JointState()
    legs = a["joints_rad"]["legs"]
    j.leg_count = min(len(legs), MAX_LEGS)
    j.joints_per_leg = min(len(legs[0]), MAX_LEG_JOINTS) if legs else 0
    for c in anchored_from["claws"]:
        if c["anchored"] and 1 <= c["claw"] <= MAX_LEGS:
            j.anchored_mask |= 1 << (c["claw"] - 1)
    for leg in range(j.leg_count):
        for k in range(j.joints_per_leg):
            counts = encoder_counts(legs[leg][k] + w * (b["joints_rad"]["legs"][leg][k] - legs[leg][k]))
            j.leg_encoder_counts[leg][k] = counts
            j.leg_joints_rad[leg][k] = decoded(counts)
    for k, angle in enumerate(a["joints_rad"]["arm"][:ARM_JOINTS]):
        counts = encoder_counts(angle + w * (b["joints_rad"]["arm"][k] - angle))
        j.arm_encoder_counts[k] = counts
        j.arm_joints_rad[k] = decoded(counts)
    return j


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", required=True)
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--world-clock", help="default: recordings/RUN/sim_clock.json")
    parser.add_argument("--rate", type=float, default=200.0, help="readings a second")
    parser.add_argument("--clock-offset-ms", type=float, default=0.0, help="this controller's clock minus the host's")
    parser.add_argument("--joint-topic", default="sgloc/robot/joint_state")
    parser.add_argument("--gait-topic", default="sgloc/robot/gait_events")
    parser.add_argument("--sgloc", default=shutil.which("sgloc") or "sgloc", help="the sgloc binary (for the scenario's truth)")
    parser.add_argument("--wait", type=float, default=3600.0, help="seconds to wait for the world to start")
    args = parser.parse_args()

    frames, events = truth_of(args.scenario, args.sgloc)
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    config = iox2.config.default()
    # sgloc runs each pipeline under its own prefix (libs/runtime/src/ports.rs: run_config).
    config.global_cfg.prefix = iox2.FileName.new(f"sgloc_{args.run_id}_")
    node = iox2.NodeBuilder.new().config(config).create(iox2.ServiceType.Ipc)
    joints, gait = Topic(node, args.joint_topic, JointState), Topic(node, args.gait_topic, GaitEvent)

    world = wait_for(args.world_clock or os.path.join("recordings", args.run_id, "sim_clock.json"), args.wait)
    offset_ns = int(args.clock_offset_ms * 1e6)
    period = 1.0 / args.rate
    plays = max(world["plays"], 1)
    per_play = world["frames_per_play"]
    # Each event half a frame before the frame that first shows it, in frames since the epoch.
    # (Stable: the events of one frame keep the session's order.)
    timeline = sorted(((p * per_play + e["frame"] - 0.5, e) for p in range(plays) for e in events), key=lambda t: t[0])
    now = time.time_ns()
    done_at = (now - world["epoch_ns"]) / world["period_ns"]
    nxt = sum(1 for at, _ in timeline if at <= done_at)  # events before we started are not ours
    readings = sent_events = 0
    print(f"controller: {len(frames)} frames, {len(events)} gait events a play, readings at {args.rate:g} Hz, clock {args.clock_offset_ms:+g} ms", file=sys.stderr)
    tick = time.monotonic()
    while True:
        now = time.time_ns()
        at = (now - world["epoch_ns"]) / world["period_ns"]
        if at > plays * per_play + 1:
            break
        while nxt < len(timeline) and timeline[nxt][0] <= at:
            when, e = timeline[nxt]
            g = GaitEvent()
            g.sequence = sent_events
            g.controller_time_ns = int(world["epoch_ns"] + when * world["period_ns"]) + offset_ns
            g.kind, g.cycle, g.claw = KINDS[e["kind"]], e["cycle"], e["claw"]
            g.commanded_body_step_mm[0], g.commanded_body_step_mm[1] = e["step_mm"]
            gait.send(g)
            sent_events += 1
            nxt += 1
        j = reading(frames, world, now)
        j.sequence = readings
        j.controller_time_ns = now + offset_ns
        j.gait_events_published = sent_events
        joints.send(j)
        readings += 1
        tick += period
        time.sleep(max(0.0, tick - time.monotonic()))
    for topic, payload in ((joints, JointState()), (gait, GaitEvent())):
        payload.sequence = readings if topic is joints else sent_events
        payload.controller_time_ns = time.time_ns() + offset_ns
        payload.flags = FRAME_FLAG_END_OF_STREAM
        topic.send(payload)
    print(f"controller: {readings} readings, {sent_events} gait events; the session is over", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
