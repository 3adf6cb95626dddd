#!/usr/bin/env python3
"""An independent ROS 2 peer for defnet's DDS test: Cyclone DDS through its Python binding.

Test tooling only (the product is Rust). Used by tests/node_dds.rs inside a network namespace
that holds only `lo`:

  serve --bag PATH --rate HZ --wait S --linger S [--bad-cdr N] [--duration S]
      Publishes the bag's /camera/camera_info, /camera/image_raw and /camera/flow over DDS
      at HZ frames per second (after waiting up to S seconds for defnet's subscriptions), and
      meanwhile receives /defnet/forecast/k5, /defnet/forecast/k10, /defnet/depth/k5 and
      /diagnostics, then lingers S seconds for the last outputs. With --bad-cdr N it first
      sends N samples on /camera/image_raw whose bytes do not decode as sensor_msgs/Image.
      With --duration it loops the bag for S seconds, shifting every stamp of loop i by i
      times the bag's length so time keeps going forward (a soak). Prints a JSON report:
      what it sent and, per output topic, what it received.

Types are declared here from the ROS 2 .msg definitions with the DDS names rmw uses
(`pkg::msg::dds_::Type_`), on unkeyed topics `rt/<name>`, XCDR1 data representation.
"""

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class NotAnImage(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    """Same DDS type name, other layout: its bytes are malformed CDR for a real Image reader."""
    height: uint32


@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32
    y_offset: uint32
    height: uint32
    width: uint32
    do_rectify: bool


@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header
    height: uint32
    width: uint32
    distortion_model: str
    d: sequence[float64]
    k: array[float64, 9]
    r: array[float64, 9]
    p: array[float64, 12]
    binning_x: uint32
    binning_y: uint32
    roi: RegionOfInterest


@dataclass
class DepthForecast(IdlStruct, typename="defnet_msgs::msg::dds_::DepthForecast_"):
    header: Header
    source_stamp: Time
    horizon_frames: uint32
    horizon_sec: float64
    depth: Image
    min_depth: float32
    max_depth: float32
    scale_mode: uint8
    model_id: str


@dataclass
class PointField(IdlStruct, typename="sensor_msgs::msg::dds_::PointField_"):
    name: str
    offset: uint32
    datatype: uint8
    count: uint32


@dataclass
class PointCloud2(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    header: Header
    height: uint32
    width: uint32
    fields: sequence[PointField]
    is_bigendian: bool
    point_step: uint32
    row_step: uint32
    data: sequence[uint8]
    is_dense: bool


@dataclass
class Clock(IdlStruct, typename="rosgraph_msgs::msg::dds_::Clock_"):
    clock: Time


@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str
    value: str


@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: uint8
    name: str
    message: str
    hardware_id: str
    values: sequence[KeyValue]


@dataclass
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header
    status: sequence[DiagnosticStatus]


def qos(reliable=False, depth=5):
    rel = Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)) if reliable else Policy.Reliability.BestEffort
    return Qos(
        rel,
        Policy.Durability.Volatile,
        Policy.History.KeepLast(depth),
        Policy.DataRepresentation(use_cdrv0_representation=True),
    )


def header(h, shift_ns=0):
    ns = int(h.stamp.sec) * 10**9 + int(h.stamp.nanosec) + shift_ns
    return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=h.frame_id)


def read_bag(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    from pathlib import Path

    store = get_typestore(Stores.ROS2_JAZZY)
    out = []
    with AnyReader([Path(path)], default_typestore=store) as reader:
        wanted = [c for c in reader.connections
                  if c.topic in ("/camera/image_raw", "/camera/flow", "/camera/camera_info")]
        for conn, t, raw in reader.messages(connections=wanted):
            out.append((conn.topic, t, reader.deserialize(raw, conn.msgtype)))
    return out


def to_dds(topic, m, shift_ns=0):
    if topic == "/camera/camera_info":
        r = m.roi
        return CameraInfo(
            header=header(m.header, shift_ns), height=int(m.height), width=int(m.width),
            distortion_model=m.distortion_model, d=[float(x) for x in m.d],
            k=[float(x) for x in m.k], r=[float(x) for x in m.r], p=[float(x) for x in m.p],
            binning_x=int(m.binning_x), binning_y=int(m.binning_y),
            roi=RegionOfInterest(int(r.x_offset), int(r.y_offset), int(r.height), int(r.width),
                                 bool(r.do_rectify)))
    return Image(header=header(m.header, shift_ns), height=int(m.height), width=int(m.width),
                 encoding=m.encoding, is_bigendian=int(m.is_bigendian), step=int(m.step),
                 data=m.data.tobytes())


def serve(args):
    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
    sensor = qos(False, 5)
    w_img = DataWriter(dp, Topic(dp, "rt/camera/image_raw", Image), qos=sensor)
    w_flow = DataWriter(dp, Topic(dp, "rt/camera/flow", Image), qos=sensor)
    w_info = DataWriter(dp, Topic(dp, "rt/camera/camera_info", CameraInfo), qos=sensor)
    # As `ros2 bag play --clock`: the bag's time on /clock (rclcpp's ClockQoS, best effort).
    w_clock = DataWriter(dp, Topic(dp, "rt/clock", Clock), qos=qos(False, 1)) if args.clock else None
    t_depth = Topic(dp, "rt/defnet/depth/k5", Image)
    t_info = Topic(dp, "rt/defnet/depth/k5/camera_info", CameraInfo)
    # The depth image and its camera_info twice: a BEST_EFFORT reader (sensor data) and a
    # RELIABLE one (RViz2's and `ros2 topic echo`'s default); both must match the node.
    # "@reliable" names the second in the report.
    readers = {
        "/defnet/forecast/k5": DataReader(dp, Topic(dp, "rt/defnet/forecast/k5", DepthForecast), qos=qos(False, 50)),
        "/defnet/forecast/k10": DataReader(dp, Topic(dp, "rt/defnet/forecast/k10", DepthForecast), qos=qos(False, 50)),
        "/defnet/depth/k5": DataReader(dp, t_depth, qos=qos(False, 50)),
        "/defnet/depth/k5@reliable": DataReader(dp, t_depth, qos=qos(True, 50)),
        "/defnet/depth/k5/camera_info": DataReader(dp, t_info, qos=qos(False, 50)),
        "/defnet/depth/k5/camera_info@reliable": DataReader(dp, t_info, qos=qos(True, 50)),
        "/diagnostics": DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray), qos=qos(True, 50)),
    }
    if args.check_points:
        t_points = Topic(dp, "rt/defnet/points/k5", PointCloud2)
        readers["/defnet/points/k5"] = DataReader(dp, t_points, qos=qos(False, 50))
        readers["/defnet/points/k5@reliable"] = DataReader(dp, t_points, qos=qos(True, 50))
    received = {k: [] for k in readers}
    clouds = {k: [] for k in readers if k.startswith("/defnet/points")}
    # Depth images and intrinsics by stamp, for checking the point clouds against them.
    depth_by_stamp, k_by_stamp = {}, {}

    def check_cloud(s):
        """Each point must project onto a pixel of the depth image of its stamp whose depth
        is its z: u = fx x / z + cx, v = fy y / z + cy."""
        stamp = s.header.stamp.sec * 10**9 + s.header.stamp.nanosec
        fields = [(f.name, f.offset, f.datatype, f.count) for f in s.fields]
        pts = memoryview(bytes(s.data)).cast("f")
        n = s.width * s.height
        entry = {"stamp_ns": stamp, "points": n, "fields": fields, "point_step": s.point_step,
                 "is_dense": bool(s.is_dense), "frame_id": s.header.frame_id}
        depth, k = depth_by_stamp.get(stamp), k_by_stamp.get(stamp)
        if depth is not None and k is not None and s.point_step == 12:
            d, w, h = depth
            fx, cx, fy, cy = k[0], k[2], k[4], k[5]
            on = 0
            for i in range(n):
                x, y, z = pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]
                u, v = fx * x / z + cx, fy * y / z + cy
                ui, vi = round(u), round(v)
                if abs(u - ui) < 1e-3 and abs(v - vi) < 1e-3 and 0 <= ui < w and 0 <= vi < h \
                        and abs(d[vi * w + ui] - z) <= 1e-5 * z:
                    on += 1
            entry["on_depth_image"] = on
            entry["valid_pixels"] = sum(1 for z in d if math.isfinite(z) and 0 < z <= 80.0)
        return entry

    def poll():
        for name, r in readers.items():
            for s in r.take(N=100):
                if not hasattr(s, "header"):
                    continue  # an invalid-data sample (e.g. writer disposal)
                if name == "/diagnostics":
                    st = s.status[0]
                    received[name].append({"level": int(st.level), "message": st.message,
                                           "stamp_ns": s.header.stamp.sec * 10**9 + s.header.stamp.nanosec,
                                           "values": {kv.key: kv.value for kv in st.values}})
                    continue
                if name.startswith("/defnet/points"):
                    # Checked after the drive: separate topics keep no order, so under load
                    # a cloud can be taken before the depth image or camera_info of its stamp.
                    clouds[name].append(s)
                    continue
                if name.split("@")[0].endswith("/camera_info"):
                    if name == "/defnet/depth/k5/camera_info":
                        k_by_stamp[s.header.stamp.sec * 10**9 + s.header.stamp.nanosec] = list(s.k)
                    received[name].append({
                        "stamp_ns": s.header.stamp.sec * 10**9 + s.header.stamp.nanosec,
                        "frame_id": s.header.frame_id, "width": s.width, "height": s.height,
                        "k": [float(x) for x in s.k], "p": [float(x) for x in s.p]})
                    continue
                img = s.depth if name.startswith("/defnet/forecast") else s
                depths = [x for x in memoryview(bytes(img.data)).cast("f")]
                # +inf (REP 118: beyond range) is valid depth but not JSON: counted apart.
                finite = [d for d in depths if math.isfinite(d)]
                if name == "/defnet/depth/k5" and args.check_points:
                    depth_by_stamp[img.header.stamp.sec * 10**9 + img.header.stamp.nanosec] = (
                        depths, img.width, img.height)
                entry = {
                    "stamp_ns": img.header.stamp.sec * 10**9 + img.header.stamp.nanosec,
                    "frame_id": img.header.frame_id, "width": img.width, "height": img.height,
                    "encoding": img.encoding, "min": min(finite) if finite else None,
                    "max": max(finite) if finite else None, "received": time.time(),
                    "infinite": sum(1 for d in depths if d == float("inf")),
                }
                if name.startswith("/defnet/forecast"):
                    entry.update(source_ns=s.source_stamp.sec * 10**9 + s.source_stamp.nanosec,
                                 k=int(s.horizon_frames), horizon_sec=s.horizon_sec,
                                 scale_mode=int(s.scale_mode), model_id=s.model_id)
                received[name].append(entry)

    # Wait for matching in both directions: defnet's readers to our writers, and defnet's
    # writers to our readers (so that no forecast is published before we listen).
    def wait_matched(check):
        t0 = time.time()
        while time.time() - t0 < args.wait and not check():
            time.sleep(0.05)
        return check()

    wait_matched(lambda: all(len(w.get_matched_subscriptions()) > 0
                             for w in (w_img, w_flow, w_info)))
    wait_matched(lambda: all(len(r.get_matched_publications()) > 0 for r in readers.values()))
    matched = {n: len(w.get_matched_subscriptions()) for n, w in
               (("image", w_img), ("flow", w_flow), ("camera_info", w_info))}
    matched["outputs"] = {n: len(r.get_matched_publications()) for n, r in readers.items()}
    # Each side reports only its own view of a match: the node's diagnostics reaching us
    # proves that its writers know our readers too.
    diagnostics = received["/diagnostics"]
    msgs = read_bag(args.bag)

    t_wait = time.time()

    def tick_clock():
        # Before the drive the clock runs from 10 s before its first frame (a node on sim
        # time reports nothing before its first /clock, nor before a period of it passed).
        if w_clock is not None:
            first = next(m for t, _, m in msgs if t == "/camera/image_raw").header.stamp
            ns = first.sec * 10**9 + first.nanosec - 10**10 + int((time.time() - t_wait) * 1e9)
            w_clock.write(Clock(clock=Time(sec=ns // 10**9, nanosec=ns % 10**9)))

    matched["data_back"] = wait_matched(lambda: (tick_clock(), poll(), len(diagnostics) > 0)[2])
    if args.bad_cdr:
        w_bad = DataWriter(dp, Topic(dp, "rt/camera/image_raw", NotAnImage), qos=sensor)
        matched["bad_cdr"] = wait_matched(lambda: len(w_bad.get_matched_subscriptions()) > 0)

        def counted():
            poll()
            return int(diagnostics[-1]["values"].get("malformed_cdr", "0")) if diagnostics else 0

        # Best effort keeps nothing to resend: until the node has counted all of them (its
        # reader may learn of this writer after we learn of its reader), send what is missing.
        t0 = time.time()
        while counted() < args.bad_cdr and time.time() - t0 < args.wait:
            for i in range(args.bad_cdr - counted()):
                w_bad.write(NotAnImage(height=7))
                time.sleep(0.05)
            t1 = time.time()
            while counted() < args.bad_cdr and time.time() - t1 < 3.0:
                time.sleep(0.1)
        matched["bad_cdr_counted"] = counted()
    # Like a camera driver that was already running: one camera_info before the drive, so
    # that the first frame does not race its own camera_info (separate DDS topics keep no
    # order; under load the image and flow of frame 0 could arrive first and be dropped).
    first_info = next(m for t, _, m in msgs if t == "/camera/camera_info")
    w_info.write(to_dds("/camera/camera_info", first_info, 0))
    time.sleep(0.3)
    image_ns = [int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec)
                for t, _, m in msgs if t == "/camera/image_raw"]
    # A loop is the bag's length plus one frame period, so stamps stay evenly spaced.
    loop_ns = image_ns[-1] - image_ns[0] + (image_ns[1] - image_ns[0])
    sent = {"image": 0, "flow": 0, "camera_info": 0}
    frame_period = 1.0 / args.rate
    start = time.time()
    next_t = start
    stamps = []
    loop = 0
    while True:
        shift = loop * loop_ns
        for topic, _t, m in msgs:
            if topic == "/camera/image_raw":
                # Pace by frames: one image (with its flow and info) per period.
                now = time.time()
                if next_t > now:
                    time.sleep(next_t - now)
                next_t += frame_period
                stamps.append(int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec) + shift)
                if w_clock is not None:
                    ns = stamps[-1]
                    w_clock.write(Clock(clock=Time(sec=ns // 10**9, nanosec=ns % 10**9)))
            d = to_dds(topic, m, shift)
            {"/camera/image_raw": w_img, "/camera/flow": w_flow, "/camera/camera_info": w_info}[topic].write(d)
            sent[topic.rsplit("/", 1)[1].replace("image_raw", "image")] += 1
            poll()
        loop += 1
        if args.duration is None or time.time() - start >= args.duration:
            break
    end = time.time() + args.linger
    while time.time() < end:
        poll()
        time.sleep(0.02)
    poll()
    for name, samples in clouds.items():
        received[name] = [check_cloud(s) for s in samples]
    print(json.dumps({"matched": matched, "sent": sent, "image_stamps": stamps,
                      "received": received}))


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("serve")
    s.add_argument("--bag", required=True)
    s.add_argument("--rate", type=float, default=10.0)
    s.add_argument("--wait", type=float, default=20.0)
    s.add_argument("--linger", type=float, default=5.0)
    s.add_argument("--bad-cdr", type=int, default=0)
    s.add_argument("--duration", type=float, default=None)
    s.add_argument("--clock", action="store_true",
                   help="publish /clock (rosgraph_msgs/Clock) at the bag time of each image")
    s.add_argument("--check-points", action="store_true",
                   help="read /defnet/points/k5 (best effort and reliable) and check each "
                        "cloud against the depth image and camera_info of its stamp")
    args = ap.parse_args()
    serve(args)


if __name__ == "__main__":
    sys.exit(main())
