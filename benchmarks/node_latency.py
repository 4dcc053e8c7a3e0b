"""End-to-end latency of the keypoint node over DDS: one command, one table.

    .venv/bin/python benchmarks/node_latency.py                    # shipped model, 30 Hz, 20 s
    .venv/bin/python benchmarks/node_latency.py --model runs/cars/model --precision bf16
    .venv/bin/python benchmarks/node_latency.py --untrained paper  # speed only: random weights
    .venv/bin/python benchmarks/node_latency.py --workers 1,2      # one worker, then two, in one run

Starts the node (``python -m kpn_ros.keypoint_node``) as a subprocess on a private
ROS domain (localhost, UDPv4), publishes camera frames (``--size``, ``--encoding``)
at ``--rate`` Hz with the header stamp set at publication, and receives
``keypoints``, both over reliable QoS by default (``--reliability best_effort`` measures
the node's default input QoS, where FastDDS with default socket buffers loses most
fragmented 640x480 frames before they reach the node). Latency is receive time minus header stamp (one machine,
one clock):
transport in, decoding, inference, packing and transport out. The first
``--warmup`` seconds are not counted. Printed: frames in / out, output rate, drop
rate, latency p50 / p95 / max, and p50 and p95 in each third of the run (a queue would
show as growth), plus the node's own /diagnostics. ``--workers`` with several values
(e.g. ``1,2``) starts the node once per value, one
after another on the same machine, and prints the output rates side by side.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image, PointCloud2
from std_msgs.msg import Header

from kpn_ros import conversions as cv
from kpn_ros import diagnostics as dg
from kpn_ros.config import DEFAULT_PRECISION, PRECISIONS, SHIPPED_MODEL, default_values
from kpn_ros.testing import make_test_image


def test_frame(width: int, height: int) -> np.ndarray:
    """A real photograph (scikit-image's astronaut) resized to the frame size."""
    import cv2
    from skimage import data

    return cv2.resize(data.astronaut(), (width, height), interpolation=cv2.INTER_AREA)


def untrained_model(kind: str, folder: Path) -> Path:
    """A randomly initialised model of the paper's or the small shape (same speed as trained)."""
    from kpn_core.checkpoint import save_model
    from kpn_core.config import ModelConfig
    from kpn_core.model import KeypointNet

    cfg = ModelConfig.paper() if kind == "paper" else ModelConfig.small()
    return save_model(folder / f"untrained-{kind}", KeypointNet(cfg))


def percentile_ms(x: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(x) * 1e3, q)) if x else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None, help=f"model file (default: the shipped {SHIPPED_MODEL.name})")
    p.add_argument(
        "--untrained", choices=("paper", "small"), help="benchmark a randomly initialised model of this shape"
    )
    p.add_argument("--precision", default=DEFAULT_PRECISION, choices=PRECISIONS)
    p.add_argument("--device", default="cpu")
    p.add_argument("--num-threads", type=int, default=0, help="torch threads in the node (0: the node's default)")
    p.add_argument(
        "--workers",
        default=str(default_values()["workers"]),
        help="the node's workers parameter (default: the node's); a comma-separated list (e.g. 1,2) runs the "
        "node once per value",
    )
    p.add_argument("--rate", type=float, default=30.0, help="publishing rate, Hz")
    p.add_argument("--duration", type=float, default=20.0, help="measured seconds")
    p.add_argument("--warmup", type=float, default=3.0, help="seconds published before measuring")
    p.add_argument("--size", default="640x480", help="frame WxH")
    p.add_argument("--encoding", default="bgr8", choices=list(cv.IMAGE_ENCODINGS))
    p.add_argument("--domain-id", type=int, default=1 + os.getpid() % 100)
    p.add_argument(
        "--reliability",
        default="reliable",
        choices=("best_effort", "reliable"),
        help="QoS of the image publisher and the node's input (image_qos.reliability); best effort "
        "loses fragmented 640x480 frames in FastDDS's UDP transport here, which is not the node's time",
    )
    p.add_argument(
        "--depth",
        type=int,
        default=None,
        help="history depth of the node's input (image_qos.depth; default: the node's)",
    )
    p.add_argument(
        "--publisher-depth",
        type=int,
        default=10,
        help="history depth of the camera's image publisher (default 10, rclpy's default QoS, as a camera driver "
        "publishing reliably has; at 1 a frame published late goes out back to back with the next and can be "
        "replaced in the publisher before it is sent, a loss that is the client's, not the node's)",
    )
    p.add_argument(
        "--transport",
        default="default",
        choices=("default", "UDPv4", "SHM", "LARGE_DATA"),
        help="FASTDDS_BUILTIN_TRANSPORTS (default: FastDDS's own, shared memory between local processes)",
    )
    args = p.parse_args(argv)
    try:
        workers = [int(w) for w in args.workers.split(",")]
    except ValueError:
        p.error(f"--workers: expected integers separated by commas, got {args.workers!r}")
    tmp = tempfile.TemporaryDirectory(prefix="kpn-bench-")
    try:
        if args.untrained:
            model = untrained_model(args.untrained, Path(tmp.name))
        else:
            model = Path(args.model) if args.model else SHIPPED_MODEL
            if not model.exists():
                print(
                    f"error: {model}: no such model (pass --model PATH, or --untrained paper for speed alone)",
                    file=sys.stderr,
                )
                return 2
        rates = {}
        for n in workers:
            rate = measure(args, model, n)
            if rate is None:
                return 1
            rates[n] = rate
    finally:
        tmp.cleanup()
    if len(rates) > 1:
        first = workers[0]
        print("output rate by workers (one after another in this run): " + ", ".join(
            f"{n}: {r:.1f} Hz ({r / rates[first]:.2f}x)" for n, r in rates.items()
        ))
    return 0


def cpu_snapshot(pid: int) -> tuple[float, ...] | None:
    """(machine busy, steal, idle, node process, this process) CPU seconds so far; None off Linux.

    From /proc/stat (all cores together) and /proc/PID/stat: the difference of two snapshots
    says how much of the machine the node and the camera client used, and how much the
    hypervisor took (steal), over the measured window.
    """
    try:
        tick = os.sysconf("SC_CLK_TCK")
        with open("/proc/stat") as f:
            user, nice, system, idle, iowait, irq, softirq, steal = (int(v) for v in f.readline().split()[1:9])
        with open(f"/proc/{pid}/stat") as f:
            utime, stime = (int(v) for v in f.read().rsplit(")", 1)[1].split()[11:13])
    except (OSError, ValueError):
        return None
    me = os.times()
    busy = user + nice + system + irq + softirq
    return busy / tick, steal / tick, (idle + iowait) / tick, (utime + stime) / tick, me.user + me.system


def missing_runs(delivered: list[bool]) -> list[int]:
    """Lengths of the runs of consecutive False in ``delivered`` (frames in publication order)."""
    runs, n = [], 0
    for ok in delivered:
        if ok:
            if n:
                runs.append(n)
            n = 0
        else:
            n += 1
    return runs + ([n] if n else [])


def describe_gaps(delivered: list[bool], period: float) -> str:
    """'25 in 4 gap(s), longest 18 frames (600 ms); 20 in gaps of 3 or more': stalls vs single drops."""
    runs = missing_runs(delivered)
    if not runs:
        return "none"
    long = sum(r for r in runs if r >= 3)
    return (f"{sum(runs)} in {len(runs)} gap(s), longest {max(runs)} frames ({max(runs) * period * 1e3:.0f} ms); "
            f"{long} in gaps of 3 or more")


def measure(args: argparse.Namespace, model: Path, workers: int) -> float | None:
    """Run the node with ``workers``, print its table; the output rate (Hz), None on failure."""
    width, height = (int(v) for v in args.size.lower().split("x"))
    depth = args.depth if args.depth is not None else default_values()["image_qos.depth"]
    dds = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    if args.transport != "default":
        dds["FASTDDS_BUILTIN_TRANSPORTS"] = args.transport
    env = {**os.environ, "ROS_DOMAIN_ID": str(args.domain_id), **dds}
    os.environ.update(dds)
    node_cmd = [
        sys.executable,
        "-m",
        "kpn_ros.keypoint_node",
        "--ros-args",
        "-p",
        f"model:={model}",
        "-p",
        f"precision:={args.precision}",
        "-p",
        f"device:={args.device}",
        "-p",
        f"num_threads:={args.num_threads}",
        "-p",
        f"workers:={workers}",
        "-p",
        f"image_qos.reliability:={args.reliability}",
        "-p",
        f"image_qos.depth:={depth}",
        "-p",
        "publish_markers:=false",
        "--log-level",
        "warn",
    ]
    node = subprocess.Popen(node_cmd, env=env)

    ctx = Context()
    rclpy.init(context=ctx, domain_id=args.domain_id)
    client = rclpy.create_node("kpn_latency_bench", context=ctx)
    sent: dict[tuple, float] = {}
    received: list[tuple[float, float]] = []  # (stamp, latency)
    received_keys: set[tuple[int, int]] = set()  # (sec, nanosec) of the stamps received
    diagnostics: list[DiagnosticArray] = []
    lock = threading.Lock()

    def on_keypoints(msg: PointCloud2) -> None:
        now = time.time()
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        with lock:
            received.append((stamp, now - stamp))
            received_keys.add((msg.header.stamp.sec, msg.header.stamp.nanosec))

    client.create_subscription(PointCloud2, "keypoints", on_keypoints, 10)
    client.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
    qos = (
        QoSProfile(depth=args.publisher_depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
        if args.reliability == "reliable"
        else qos_profile_sensor_data
    )
    pub = client.create_publisher(Image, "image", qos)
    frame = test_frame(width, height)
    template = make_test_image(frame, args.encoding, Header(frame_id="camera_optical_frame"))

    def publish() -> None:
        now = time.time()
        template.header.stamp.sec, template.header.stamp.nanosec = int(now), int((now % 1) * 1e9)
        pub.publish(template)
        with lock:
            sent[(template.header.stamp.sec, template.header.stamp.nanosec)] = now

    executor = MultiThreadedExecutor(num_threads=2, context=ctx)
    executor.add_node(client)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() == 0 or client.count_publishers("keypoints") == 0:
            if node.poll() is not None:
                print(f"error: the node exited with {node.returncode}", file=sys.stderr)
                return None
            if time.monotonic() > deadline:
                print("error: the node did not come up within 60 s", file=sys.stderr)
                return None
            time.sleep(0.05)
        period = 1.0 / args.rate
        t_start = time.time()
        t_measure, t_end = t_start + args.warmup, t_start + args.warmup + args.duration
        k, cpu_start = 0, None
        while True:  # a fixed schedule: a late publish does not shift later ones
            target = t_start + k * period
            if target >= t_end:
                break
            if cpu_start is None and target >= t_measure:
                cpu_start = cpu_snapshot(node.pid)
            time.sleep(max(0.0, target - time.time()))
            publish()
            k += 1
        cpu_end = cpu_snapshot(node.pid)
        time.sleep(1.0)  # let the last outputs arrive
    finally:
        executor.shutdown()
        client.destroy_node()
        rclpy.try_shutdown(context=ctx)
        node.send_signal(2)
        try:
            node.wait(timeout=15)
        except subprocess.TimeoutExpired:
            node.kill()

    with lock:
        n_in = sum(t_measure <= t < t_end for t in sent.values())
        lat = [(s, dt) for s, dt in received if t_measure <= s < t_end]
        in_order = sorted(sent.items(), key=lambda kv: kv[1])  # frames in publication order
        delivered = [key in received_keys for key, t in in_order if t_measure <= t < t_end]
    lat_all = [dt for _, dt in lat]
    thirds = [
        [dt for s, dt in lat if t_measure + i * args.duration / 3 <= s < t_measure + (i + 1) * args.duration / 3]
        for i in range(3)
    ]
    n_out = len(lat_all)
    print(
        f"keypoint node latency: model {model.name}, precision {args.precision}, device {args.device}, "
        f"{width}x{height} {args.encoding} at {args.rate:g} Hz for {args.duration:g} s "
        f"(after {args.warmup:g} s warm-up), "
        f"{args.reliability} depth {depth} (publisher {args.publisher_depth}), transport {args.transport}, "
        f"workers {workers}"
    )
    rows = [
        ("frames in", f"{n_in}"),
        ("frames out", f"{n_out}"),
        ("output rate", f"{n_out / args.duration:.1f} Hz"),
        ("drop rate", f"{(1 - n_out / n_in) * 100 if n_in else float('nan'):.1f} %"),
        ("latency p50", f"{percentile_ms(lat_all, 50):.1f} ms"),
        ("latency p95", f"{percentile_ms(lat_all, 95):.1f} ms"),
        ("latency max", f"{max(lat_all) * 1e3 if lat_all else float('nan'):.1f} ms"),
        ("p50 by third", " / ".join(f"{percentile_ms(t, 50):.1f}" for t in thirds) + " ms"),
        ("p95 by third", " / ".join(f"{percentile_ms(t, 95):.1f}" for t in thirds) + " ms"),
        ("frames missing", describe_gaps(delivered, period)),
    ]
    if diagnostics:
        d = dg.diagnostic_values(diagnostics[-1])
        rows.append(("node: processing", f"{float(d['processing_mean_ms']):.1f} ms mean (arrival to publish)"))
        rows.append(
            (
                "node: received/dropped",
                f"{d['frames_received']} / {d['frames_dropped']} (whole run; the rest "
                f"were replaced in DDS's depth-{depth} reader)",
            )
        )
    if cpu_start is not None and cpu_end is not None:
        busy, steal, idle, in_node, in_client = (b - a for a, b in zip(cpu_start, cpu_end, strict=True))
        cores = (busy + steal + idle) / args.duration
        rows.append(
            (
                "CPU (cores)",
                f"node {in_node / args.duration:.2f}, camera client {in_client / args.duration:.2f}, machine busy "
                f"{busy / args.duration:.2f} of {cores:.1f}, steal {steal / args.duration:.2f}",
            )
        )
    for name, value in rows:
        print(f"  {name:<24}{value}")
    return n_out / args.duration


if __name__ == "__main__":
    sys.exit(main())
