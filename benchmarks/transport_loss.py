"""How many camera frames reach a subscriber, per DDS setting: the figures behind docs/ros.md.

    .venv/bin/python benchmarks/transport_loss.py                   # every setting, 640x480 bgr8, 30 Hz, 10 s
    .venv/bin/python benchmarks/transport_loss.py --only best_effort_udp reliable_udp

For each setting a publisher process sends ``--seconds`` of frames at ``--rate`` Hz (a
real photograph, a fresh stamp per frame) and a subscriber process (no model: transport
only) counts the distinct stamps that arrived. Both run on a private ROS domain on this
machine. Settings: best effort over UDP with FastDDS's default socket buffers, over UDP
with 4 MiB socket buffers (a FastDDS XML profile; the kernel caps them at
net.core.rmem_max / wmem_max), over shared memory (FastDDS's default 512 KiB segment, and
a 4 MiB one), reliable over UDP, and JPEG (sensor_msgs/CompressedImage) best effort over UDP.
Printed: frames sent and received, the share lost, and the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

UDP_BUFFERS_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>udp_big</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>{size}</sendBufferSize>
      <receiveBufferSize>{size}</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="udp_big" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>udp_big</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <sendSocketBufferSize>{size}</sendSocketBufferSize>
      <listenSocketBufferSize>{size}</listenSocketBufferSize>
    </rtps>
  </participant>
</profiles>
"""

SHM_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_big</transport_id>
      <type>SHM</type>
      <segment_size>{size}</segment_size>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="shm_big" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>shm_big</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""

# name -> (reliability, FASTDDS_BUILTIN_TRANSPORTS or None, XML profile template or None, compressed)
SETTINGS = {
    "best_effort_udp": ("best_effort", "UDPv4", None, False),
    "best_effort_udp_4MiB_buffers": ("best_effort", None, UDP_BUFFERS_XML, False),
    "best_effort_shm_default": ("best_effort", "SHM", None, False),
    "best_effort_shm_4MiB_segment": ("best_effort", None, SHM_XML, False),
    "reliable_udp": ("reliable", "UDPv4", None, False),
    "jpeg_best_effort_udp": ("best_effort", "UDPv4", None, True),
}
SIZE = 4 * 1024 * 1024


def qos(reliability: str):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=rel)


def run_publisher(args) -> int:
    import cv2
    import rclpy
    from sensor_msgs.msg import CompressedImage, Image
    from skimage import data
    from std_msgs.msg import Header

    from kpn_ros.testing import make_test_image

    w, h = (int(v) for v in args.size.split("x"))
    frame = cv2.resize(data.astronaut(), (w, h), interpolation=cv2.INTER_AREA)
    rclpy.init()
    try:
        node = rclpy.create_node("transport_loss_pub")
        if args.compressed:
            pub = node.create_publisher(CompressedImage, "/loss/image/compressed", qos(args.reliability))
            jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))[1].tobytes()
        else:
            pub = node.create_publisher(Image, "/loss/image", qos(args.reliability))
            template = make_test_image(frame, "bgr8", Header(frame_id="camera_optical_frame"))
        deadline = time.monotonic() + 20
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)  # let the subscriber match back
        start = time.monotonic()
        n = int(args.seconds * args.rate)
        for i in range(n):
            time.sleep(max(0.0, start + i / args.rate - time.monotonic()))
            stamp = node.get_clock().now().to_msg()
            if args.compressed:
                msg = CompressedImage(format="jpeg")
                msg.data = jpeg
            else:
                msg = Image(height=template.height, width=template.width, encoding=template.encoding,
                            step=template.step, is_bigendian=template.is_bigendian)
                msg.data = template.data
            msg.header = Header(stamp=stamp, frame_id="camera_optical_frame")
            pub.publish(msg)
        print(json.dumps({"sent": n, "bytes": len(msg.data)}), flush=True)
        time.sleep(1.0)  # reliable: let the last frames go out
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return 0


def run_subscriber(args) -> int:
    import rclpy
    from sensor_msgs.msg import CompressedImage, Image

    rclpy.init()
    got: set[tuple[int, int]] = set()
    try:
        node = rclpy.create_node("transport_loss_sub")
        kind, topic = (CompressedImage, "/loss/image/compressed") if args.compressed else (Image, "/loss/image")
        node.create_subscription(kind, topic, lambda m: got.add((m.header.stamp.sec, m.header.stamp.nanosec)),
                                 qos(args.reliability))
        end = time.monotonic() + args.seconds + 25
        while time.monotonic() < end and not Path(args.stop_file).exists():
            rclpy.spin_once(node, timeout_sec=0.1)
        print(json.dumps({"received": len(got)}), flush=True)
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return 0


def measure(name: str, args, domain: int) -> dict:
    reliability, builtin, xml, compressed = SETTINGS[name]
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    env.pop("FASTDDS_BUILTIN_TRANSPORTS", None)
    tmp = Path(tempfile.mkdtemp(prefix="kpn-loss-"))
    if builtin:
        env["FASTDDS_BUILTIN_TRANSPORTS"] = builtin
    if xml:
        profile = tmp / "profile.xml"
        profile.write_text(xml.format(size=SIZE))
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(profile)
        env["RMW_FASTRTPS_USE_QOS_FROM_XML"] = "0"
    common = [sys.executable, __file__, "--rate", str(args.rate), "--seconds", str(args.seconds), "--size", args.size,
              "--reliability", reliability, "--stop-file", str(tmp / "stop")] + (["--compressed"] if compressed else [])
    sub = subprocess.Popen(common + ["--role", "sub"], env=env, stdout=subprocess.PIPE, text=True)
    time.sleep(2.0)
    pub = subprocess.run(common + ["--role", "pub"], env=env, capture_output=True, text=True, timeout=args.seconds + 60)
    (tmp / "stop").write_text("")
    out, _ = sub.communicate(timeout=60)
    sent = json.loads(pub.stdout.strip().splitlines()[-1])
    received = json.loads(out.strip().splitlines()[-1])["received"]
    return {"setting": name, "sent": sent["sent"], "received": received, "bytes": sent["bytes"],
            "lost": 1.0 - received / max(sent["sent"], 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="*", choices=list(SETTINGS), help="settings to measure (default: all)")
    p.add_argument("--rate", type=float, default=30.0)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--size", default="640x480")
    p.add_argument("--domain-id", type=int, default=1 + os.getpid() % 100)
    p.add_argument("--role", choices=("pub", "sub"), help=argparse.SUPPRESS)
    p.add_argument("--reliability", default="best_effort", help=argparse.SUPPRESS)
    p.add_argument("--compressed", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--stop-file", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role == "pub":
        return run_publisher(args)
    if args.role == "sub":
        return run_subscriber(args)
    rmem = Path("/proc/sys/net/core/rmem_max").read_text().strip()
    print(f"{args.size} frames at {args.rate:g} Hz for {args.seconds:g} s; net.core.rmem_max {rmem}; "
          f"load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)")
    print(f"{'setting':32s} {'bytes':>8s} {'sent':>6s} {'received':>9s} {'lost':>6s}")
    for name in args.only or SETTINGS:
        r = measure(name, args, args.domain_id)
        row = f"{r['setting']:32s} {r['bytes']:8d} {r['sent']:6d} {r['received']:9d} {100 * r['lost']:5.0f}%"
        print(row, flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
