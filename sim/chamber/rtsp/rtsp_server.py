#!/usr/bin/env python3
"""A simulated IP camera: a rendered session as H.264 from GStreamer's RTSP server.

Run by `sgloc serve-rtsp` (which renders the session and embeds this file); it needs Debian 12's
`python3-gi`, `gir1.2-gst-rtsp-server-1.0`, `gstreamer1.0-plugins-base|good|bad|ugly` (pnmdec, x264).

    rtsp_server.py encode --frames DIR --count N --fps F --gop G --bitrate KBPS --out DIR
        Encodes frames DIR/000000.pgm ... (the render cache's binary PGM) once, one H.264 access unit per file (OUT/000000.h264
        ...), an IDR every G frames with its SPS/PPS, no B-frames: what a camera's encoder
        sends. A camera encodes on its own chip, so the serving host does not.
    rtsp_server.py serve --units DIR --count N --fps F --gop G --port P --clock FILE [--resume]
        Serves rtsp://HOST:P/sgloc. Like a camera it is live: frame k is exposed at
        epoch + k / fps whether or not anyone watches, and a client that connects gets the next
        IDR on. The world clock (epoch, period) is written to FILE for the controller; with
        --resume the epoch already in FILE is kept (a camera that rebooted mid-session).
        Prints "ready URL" once it listens.
"""

import argparse
import json
import math
import os
import signal
import sys
import threading
import time

import gi

gi.require_version("Gst", "1.0")
gi.require_version("GstRtspServer", "1.0")
from gi.repository import GLib, Gst, GstRtspServer  # noqa: E402

MOUNT = "/sgloc"


def encode(args) -> None:
    os.makedirs(args.out, exist_ok=True)
    pipeline = Gst.parse_launch(
        f'multifilesrc location="{args.frames}/%06d.pgm" index=0 stop-index={args.count - 1} '
        f'caps="image/x-portable-graymap,framerate={args.fps}/1" ! pnmdec ! queue ! videoconvert ! video/x-raw,format=I420 ! queue ! '
        f"x264enc bitrate={args.bitrate} speed-preset=veryfast tune=zerolatency bframes=0 key-int-max={args.gop} "
        f'option-string="keyint={args.gop}:min-keyint={args.gop}:scenecut=0" ! '
        "h264parse config-interval=-1 ! video/x-h264,stream-format=byte-stream,alignment=au ! "
        f'multifilesink location="{args.out}/.%06d.h264"'
    )
    pipeline.set_state(Gst.State.PLAYING)
    bus = pipeline.get_bus()
    msg = bus.timed_pop_filtered(Gst.CLOCK_TIME_NONE, Gst.MessageType.EOS | Gst.MessageType.ERROR)
    pipeline.set_state(Gst.State.NULL)
    if msg.type == Gst.MessageType.ERROR:
        err, debug = msg.parse_error()
        raise SystemExit(f"encoding {args.frames}: {err.message} ({debug})")
    written = sorted(f for f in os.listdir(args.out) if f.startswith(".") and f.endswith(".h264"))
    if len(written) != args.count:
        raise SystemExit(f"encoding {args.frames}: {len(written)} access units for {args.count} frames")
    # Complete units only take their final names: an interrupted encoding is redone.
    for name in written:
        os.rename(os.path.join(args.out, name), os.path.join(args.out, name[1:]))


class Camera:
    """Pushes access unit k at epoch + k * period into whichever media is playing."""

    def __init__(self, args, epoch_ns: int):
        self.args = args
        self.epoch_ns = epoch_ns
        self.period_ns = round(1e9 / args.fps)

    def first_unit(self) -> int:
        """The first IDR exposed from now on."""
        k = math.ceil((time.time_ns() - self.epoch_ns) / self.period_ns)
        return max(0, math.ceil(k / self.args.gop) * self.args.gop)

    def feed(self, appsrc) -> None:
        k = self.first_unit()
        print(f"client: streaming from frame {k}", file=sys.stderr, flush=True)
        while k < self.args.count:
            due = self.epoch_ns + k * self.period_ns
            wait = (due - time.time_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            with open(os.path.join(self.args.units, f"{k:06d}.h264"), "rb") as f:
                data = f.read()
            if appsrc.emit("push-buffer", Gst.Buffer.new_wrapped(data)) != Gst.FlowReturn.OK:
                print(f"client gone at frame {k}", file=sys.stderr, flush=True)
                return
            k += 1
        appsrc.emit("end-of-stream")
        print("the session is over: end of stream", file=sys.stderr, flush=True)


def serve(args) -> None:

    factory = GstRtspServer.RTSPMediaFactory()
    factory.set_launch(
        f"( appsrc name=camera is-live=true do-timestamp=true format=time "
        f'caps="video/x-h264,stream-format=byte-stream,alignment=au,framerate={args.fps}/1" ! '
        "h264parse ! rtph264pay name=pay0 pt=96 config-interval=-1 )"
    )
    # One stream for every client, as a camera has.
    factory.set_shared(True)

    def configured(_factory, media):
        appsrc = media.get_element().get_by_name_recurse_up("camera")
        threading.Thread(target=camera.feed, args=(appsrc,), daemon=True).start()

    factory.connect("media-configure", configured)
    server = GstRtspServer.RTSPServer()
    server.set_address(args.address)
    server.set_service(str(args.port))
    server.get_mount_points().add_factory(MOUNT, factory)
    if server.attach(None) == 0:
        raise SystemExit(f"cannot listen on {args.address}:{args.port}")
    # The world clock starts once the camera is reachable: its first frame is exposed
    # start_in_s after a client could connect, however long this process took to start.
    period_ns = round(1e9 / args.fps)
    epoch_ns = None
    if args.resume and os.path.isfile(args.clock):
        with open(args.clock) as f:
            epoch_ns = json.load(f)["epoch_ns"]
    if epoch_ns is None:
        epoch_ns = time.time_ns() + int(args.start_in_s * 1e9)
        clock = {"epoch_ns": epoch_ns, "period_ns": period_ns, "frames_per_play": args.count, "plays": 1}
        os.makedirs(os.path.dirname(os.path.abspath(args.clock)), exist_ok=True)
        tmp = f"{args.clock}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            json.dump(clock, f)
        os.replace(tmp, args.clock)
    camera = Camera(args, epoch_ns)
    loop = GLib.MainLoop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        GLib.unix_signal_add(GLib.PRIORITY_DEFAULT, sig, loop.quit)
    print(f"ready rtsp://{args.address}:{server.get_bound_port()}{MOUNT}", flush=True)
    loop.run()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    e = sub.add_parser("encode")
    e.add_argument("--frames", required=True)
    e.add_argument("--count", type=int, required=True)
    e.add_argument("--fps", type=int, required=True)
    e.add_argument("--gop", type=int, required=True)
    e.add_argument("--bitrate", type=int, required=True, help="kbit/s")
    e.add_argument("--out", required=True)
    s = sub.add_parser("serve")
    s.add_argument("--units", required=True)
    s.add_argument("--count", type=int, required=True)
    s.add_argument("--fps", type=int, required=True)
    s.add_argument("--gop", type=int, required=True)
    s.add_argument("--address", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8554)
    s.add_argument("--clock", required=True)
    s.add_argument("--resume", action="store_true")
    s.add_argument("--start-in-s", type=float, default=2.0)
    args = parser.parse_args()
    Gst.init(None)
    encode(args) if args.command == "encode" else serve(args)


if __name__ == "__main__":
    main()
