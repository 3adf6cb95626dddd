#!/usr/bin/env python3
"""Independent check of defnet's bags and CDR against rosbags and mcap-ros2-support.

Test tooling only (the product is Rust). Used by tests/bag_interop.rs:

  check  --bag PATH --expect FILE --reader {rosbags,mcap_ros2}
      Reads the bag with an independent reader and compares every message with the expected
      values (JSON written by the Rust test). With rosbags it also builds each expected value as
      a rosbags message, serialises it with rosbags' CDR serialiser and requires the bytes in the
      bag to be identical, and checks every schema in the bag against rosbags' own definitions.
  write  --spec FILE --out PATH --writer {rosbags,mcap_ros2}
      Writes the values of FILE as a bag with an independent writer (rosbags writes a bag
      folder with metadata.yaml, or a bare .mcap when PATH ends in .mcap).

Expectation / spec JSON: {"messages": [{"topic", "type", "log_time", "value"}...]}.
Exit status 0 only if everything matched; a JSON report goes to stdout.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_typestore, get_types_from_msg
from rosbags.typesys.base import Nodetype

HERE = Path(__file__).resolve().parent
MSG_DIR = HERE.parent.parent / "msgs" / "ros"
NUMPY = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "uint8": np.uint8, "int8": np.int8,
    "uint16": np.uint16, "int16": np.int16, "uint32": np.uint32, "int32": np.int32,
    "uint64": np.uint64, "int64": np.int64, "float32": np.float32, "float64": np.float64,
}


def typestore():
    """The Jazzy store plus defnet_msgs, registered from the .msg files of the repository."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for msg in sorted(MSG_DIR.glob("*/msg/*.msg")):
        name = f"{msg.parent.parent.name}/msg/{msg.stem}"
        types.update(get_types_from_msg(msg.read_text(), name))
    store.register(types)
    return store


def build(store, typename, value):
    """A rosbags message object of `typename` from its JSON form."""
    cls = store.types[typename]
    _, fields = store.fielddefs[typename]
    kwargs = {}
    for name, (node, detail) in fields:
        kwargs[name] = build_field(store, node, detail, value[name])
    return cls(**kwargs)


def build_field(store, node, detail, v):
    if node == Nodetype.NAME:
        return build(store, detail, v)
    if node == Nodetype.BASE:
        base = detail[0]
        if base == "string":
            return v
        if base == "bool":
            return bool(v)
        if base in ("float32", "float64"):
            return float(NUMPY[base](v))
        if base == "byte" and v > 127:
            # rosbags packs `byte` (an unsigned octet in ROS 2) as a signed char: same bits.
            return int(v) - 256
        return int(v)
    (sub_node, sub_detail), _ = detail
    if sub_node == Nodetype.BASE and sub_detail[0] != "string":
        return np.array(v, dtype=NUMPY[sub_detail[0]])
    return [build_field(store, sub_node, sub_detail, x) for x in v]


def compare(store, typename, actual, expected, path, out):
    """Typed comparison of a decoded message (attribute access) with its JSON form."""
    _, fields = store.fielddefs[typename]
    for name, (node, detail) in fields:
        compare_field(store, node, detail, getattr(actual, name), expected[name], f"{path}.{name}", out)


def compare_field(store, node, detail, a, e, path, out):
    if node == Nodetype.NAME:
        return compare(store, detail, a, e, path, out)
    if node == Nodetype.BASE:
        base = detail[0]
        if base in ("float32", "float64"):
            ok = NUMPY[base](a) == NUMPY[base](e) and np.signbit(NUMPY[base](a)) == np.signbit(NUMPY[base](e))
        elif base == "bool":
            ok = bool(a) == bool(e)
        elif base == "string":
            ok = a == e
        elif base == "byte":
            a = a[0] if isinstance(a, (bytes, bytearray)) else a
            ok = int(a) & 0xFF == int(e) & 0xFF
        else:
            ok = int(a) == int(e)
        if not ok:
            out.append(f"{path}: got {a!r}, expected {e!r}")
        return None
    (sub_node, sub_detail), _ = detail
    a = list(a) if not isinstance(a, (bytes, bytearray)) else list(a)
    if len(a) != len(e):
        out.append(f"{path}: length {len(a)}, expected {len(e)}")
        return None
    for i, (x, y) in enumerate(zip(a, e)):
        compare_field(store, sub_node, sub_detail, x, y, f"{path}[{i}]", out)
    return None


def read_rosbags(path):
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)], default_typestore=typestore()) as reader:
        schemas = {c.msgtype: c.msgdef.data for c in reader.connections}
        for conn, stamp, raw in reader.messages():
            yield conn.topic, conn.msgtype, stamp, bytes(raw), reader.deserialize(raw, conn.msgtype), schemas


def read_mcap_ros2(path):
    from mcap_ros2.reader import read_ros2_messages

    for m in read_ros2_messages(str(path)):
        yield m.channel.topic, m.schema.name, m.log_time_ns, b"", m.ros_msg, None


def check_schemas(store, schemas, out):
    """Every schema in the bag parses to rosbags' own definition of that type."""
    for typename, text in schemas.items():
        parsed = get_types_from_msg(text, typename)
        for name, definition in parsed.items():
            consts, fields = store.fielddefs[name]
            pconsts, pfields = definition
            norm = lambda fs: [(n, repr(d)) for n, d in fs]
            if norm(pfields) != norm(fields) or sorted(map(repr, pconsts)) != sorted(map(repr, consts)):
                out.append(f"schema {typename}: block {name} differs from rosbags' definition")


def check(args):
    expected = json.loads(Path(args.expect).read_text())["messages"]
    store = typestore()
    reader = read_rosbags if args.reader == "rosbags" else read_mcap_ros2
    problems, count, serialised_equal = [], 0, 0
    got = list(reader(args.bag))
    if len(got) != len(expected):
        problems.append(f"read {len(got)} messages, expected {len(expected)}")
    for i, ((topic, typename, stamp, raw, msg, schemas), exp) in enumerate(zip(got, expected)):
        where = f"message {i} ({exp['topic']})"
        if (topic, typename, stamp) != (exp["topic"], exp["type"], exp["log_time"]):
            problems.append(f"{where}: got {topic} {typename} @{stamp}, expected {exp['type']} @{exp['log_time']}")
            continue
        compare(store, typename, msg, exp["value"], where, problems)
        if args.reader == "rosbags":
            mine = bytes(store.serialize_cdr(build(store, typename, exp["value"]), typename))
            if mine != raw:
                problems.append(f"{where}: bag bytes differ from rosbags' serialisation "
                                f"({len(raw)} vs {len(mine)} bytes, first difference at "
                                f"{next((j for j, (x, y) in enumerate(zip(raw, mine)) if x != y), min(len(raw), len(mine)))})")
            else:
                serialised_equal += 1
        count += 1
    if args.reader == "rosbags" and got:
        check_schemas(store, got[0][5], problems)
    print(json.dumps({"reader": args.reader, "messages": count, "bytes_equal": serialised_equal,
                      "problems": problems[:50], "problem_count": len(problems)}))
    return 1 if problems else 0


def write(args):
    spec = json.loads(Path(args.spec).read_text())["messages"]
    store = typestore()
    out = Path(args.out)
    if args.writer == "rosbags":
        from rosbags.rosbag2 import StoragePlugin, Writer

        kwargs = dict(version=9, storage_plugin=StoragePlugin.MCAP)
        with Writer(out, **kwargs) as writer:
            conns = {}
            for m in spec:
                key = m["topic"]
                if key not in conns:
                    conns[key] = writer.add_connection(m["topic"], m["type"], typestore=store)
                data = store.serialize_cdr(build(store, m["type"], m["value"]), m["type"])
                writer.write(conns[key], m["log_time"], data)
    else:
        from mcap_ros2.writer import Writer

        with open(out, "wb") as f:
            writer = Writer(f)
            schemas = {}
            for m in spec:
                if m["type"] not in schemas:
                    text, _ = store.generate_msgdef(m["type"], ros_version=2)
                    schemas[m["type"]] = writer.register_msgdef(m["type"], text)
                msg = to_plain(store, m["type"], m["value"])
                writer.write_message(m["topic"], schemas[m["type"]], msg, log_time=m["log_time"],
                                     publish_time=m["log_time"])
            writer.finish()
    print(json.dumps({"writer": args.writer, "messages": len(spec), "out": str(out)}))
    return 0


def to_plain(store, typename, value):
    """JSON form with uint8[] as bytes, which mcap-ros2-support's encoder expects."""
    _, fields = store.fielddefs[typename]
    out = {}
    for name, (node, detail) in fields:
        v = value[name]
        if node == Nodetype.NAME:
            v = to_plain(store, detail, v)
        elif node in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            (sub_node, sub_detail), _ = detail
            if sub_node == Nodetype.NAME:
                v = [to_plain(store, sub_detail, x) for x in v]
            elif sub_detail[0] in ("uint8", "byte", "char"):
                v = bytes(v)
        out[name] = v
    return out


def summary(args):
    """Topic counts and types as rosbags and mcap-ros2-support see a bag."""
    from rosbags.highlevel import AnyReader

    counts, types = {}, {}
    with AnyReader([Path(args.bag)], default_typestore=typestore()) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            types[conn.topic] = conn.msgtype
    mcap_counts = {}
    if Path(args.bag).is_file():
        for m in read_mcap_ros2(args.bag):
            mcap_counts[m[0]] = mcap_counts.get(m[0], 0) + 1
    print(json.dumps({"rosbags": counts, "types": types, "mcap_ros2": mcap_counts}))
    return 0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check")
    c.add_argument("--bag", required=True)
    c.add_argument("--expect", required=True)
    c.add_argument("--reader", choices=["rosbags", "mcap_ros2"], required=True)
    w = sub.add_parser("write")
    w.add_argument("--spec", required=True)
    w.add_argument("--out", required=True)
    w.add_argument("--writer", choices=["rosbags", "mcap_ros2"], required=True)
    s = sub.add_parser("summary")
    s.add_argument("--bag", required=True)
    args = p.parse_args()
    sys.exit({"check": check, "write": write, "summary": summary}[args.cmd](args))


if __name__ == "__main__":
    main()
