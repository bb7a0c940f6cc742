#!/usr/bin/env python3
"""Write a ROS 2 bag (rosbag2, MCAP storage) from a terrasense recording bundle.

The ROS 2 bag tests (issue 14) feed the service bags that follow the public contract
(/work/shared/CONTRACT.md, "ROS 2 bags"). This script makes them from a simulated drive's
bundle with the PyPI package `rosbags`, never with the project's own code: the Rust bag reader
is then tested against a writer it did not write, so a misreading of the format shows up as a
failure instead of being mirrored on both sides.

    bag_from_bundle.py BUNDLE --out DIR [--single-mcap FILE.mcap] [options]
    bag_from_bundle.py --self-check BUNDLE      # writes a matrix of bags and reads them back

What goes in (all timestamps are integer nanoseconds parsed exactly from the bundle's text):
  /camera/image_raw/compressed  sensor_msgs/msg/CompressedImage (jpeg as-is, or png), or
  /camera/image_raw             sensor_msgs/msg/Image (rgb8, bgr8, mono8); stamp = frame time
  /camera/camera_info           sensor_msgs/msg/CameraInfo, at the first frame and every N frames
  /audio/audio_stamped          audio_common_msgs/msg/AudioDataStamped (or /audio/audio AudioData)
  /audio/audio_info             audio_common_msgs/msg/AudioInfo, once at the audio start
  /tf_static                    base_link -> camera_optical_frame (or via camera_link)
  /tf                           map -> odom (1 Hz, drifting) and odom -> base_link per TUM pose,
                                composing exactly to the TUM pose when map -> odom is
                                interpolated linearly / by slerp at the odom -> base_link stamps
Log time = header stamp (+ --log-delay-ms); messages are written in log-time order.

Images other than jpeg need a JPEG decoder: Pillow (imported only then).
"""

from __future__ import annotations

import argparse
import bisect
import csv
import heapq
import json
import math
import shutil
import sys
import tempfile
import wave
from decimal import ROUND_HALF_EVEN, Decimal
from io import BytesIO
from pathlib import Path

import numpy as np
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

# audio_common_msgs as the contract states them (ROS 2 audio_common).
AUDIO_MSGS = {
    'audio_common_msgs/msg/AudioData': 'uint8[] data\n',
    'audio_common_msgs/msg/AudioDataStamped': 'std_msgs/Header header\nAudioData audio\n',
    'audio_common_msgs/msg/AudioInfo': (
        'uint8 channels\nuint32 sample_rate\nstring sample_format\nuint32 bitrate\n'
        'string coding_format\n'
    ),
}
SAMPLE_BITS = {'S16LE': 16, 'S24LE': 24, 'S32LE': 32, 'F32LE': 32}
CAMERA_FRAME = 'camera_optical_frame'
NS = 10**9


def make_typestore():
    store = get_typestore(Stores.ROS2_JAZZY)
    for name, text in AUDIO_MSGS.items():
        store.register(get_types_from_msg(text, name))
    return store


TS = make_typestore()
T = TS.types


def to_ns(text) -> int:
    """Seconds as decimal text (or Decimal) -> integer nanoseconds, exactly."""
    return int((Decimal(text) * NS).to_integral_value(ROUND_HALF_EVEN))


def stamp(ns: int):
    return T['builtin_interfaces/msg/Time'](sec=ns // NS, nanosec=ns % NS)


def header(ns: int, frame_id: str):
    return T['std_msgs/msg/Header'](stamp=stamp(ns), frame_id=frame_id)


# ---------------------------------------------------------------- rigid transforms, (x,y,z,w)


def qnorm(q):
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q)


def qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def qconj(q):
    return np.array([-q[0], -q[1], -q[2], q[3]])


def qrot(q, v):
    """R(q) v for a unit quaternion q."""
    u, w = np.asarray(q[:3]), q[3]
    t = 2.0 * np.cross(u, v)
    return np.asarray(v) + w * t + np.cross(u, t)


def compose(a, b):
    """(ta, qa) o (tb, qb): the pose b given in frame a, expressed in a's parent."""
    return a[0] + qrot(a[1], b[0]), qmul(a[1], b[1])


def invert(a):
    qi = qconj(a[1])
    return -qrot(qi, a[0]), qi


def slerp(a, b, u):
    a, b = qnorm(a), qnorm(b)
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    theta = math.acos(min(1.0, dot))
    if theta < 1e-12:
        return qnorm(a + u * (b - a))
    s = math.sin(theta)
    return (math.sin((1 - u) * theta) / s) * a + (math.sin(u * theta) / s) * b


def interp(samples, t_ns):
    """Pose at t_ns from time-sorted [(ns, (t, q))]: linear position, slerp, clamped to the ends."""
    times = [s[0] for s in samples]
    i = bisect.bisect_right(times, t_ns) - 1
    if i < 0:
        return samples[0][1]
    if i >= len(samples) - 1:
        return samples[-1][1]
    (na, (ta, qa)), (nb, (tb, qb)) = samples[i], samples[i + 1]
    u = (t_ns - na) / (nb - na)
    return ta + u * (tb - ta), slerp(qa, qb, u)


def quat_rpy(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ])


def map_to_odom(s: float):
    """A non-identity map -> odom, drifting slowly with s seconds since the first pose."""
    t = np.array([3.0 + 0.02 * s, -2.0 + 0.01 * s, 0.05])
    return t, quat_rpy(0.004, -0.003, 0.3 + 0.001 * s)


def tf_msg(ns, parent, child, pose):
    (x, y, z), (qx, qy, qz, qw) = pose
    return T['geometry_msgs/msg/TransformStamped'](
        header=header(ns, parent),
        child_frame_id=child,
        transform=T['geometry_msgs/msg/Transform'](
            translation=T['geometry_msgs/msg/Vector3'](x=float(x), y=float(y), z=float(z)),
            rotation=T['geometry_msgs/msg/Quaternion'](
                x=float(qx), y=float(qy), z=float(qz), w=float(qw)),
        ),
    )


def tf_list(*transforms):
    return T['tf2_msgs/msg/TFMessage'](transforms=list(transforms))


# ---------------------------------------------------------------- bundle


class Bundle:
    def __init__(self, root: Path):
        self.root = root
        text = (root / 'recording.json').read_text()
        self.manifest = m = json.loads(text)
        self.audio_start_ns = to_ns(json.loads(text, parse_float=Decimal)['audio']['start_time'])
        with open(root / m['frames']['index'], newline='') as f:
            rows = list(csv.DictReader(f))
        self.frames = [(to_ns(r['timestamp'].strip()), root / r['file'].strip()) for r in rows]
        self.poses = []  # (ns, (t, q normalised))
        for line in (root / m['poses']['file']).read_text().splitlines():
            if line.strip() and not line.lstrip().startswith('#'):
                f = line.split()
                self.poses.append((to_ns(f[0]), (np.array([float(v) for v in f[1:4]]),
                                                 qnorm([float(v) for v in f[4:8]]))))
        with wave.open(str(root / m['audio']['file']), 'rb') as w:
            self.rate, ch, width = w.getframerate(), w.getnchannels(), w.getsampwidth()
            raw = w.readframes(w.getnframes())
        if width == 3:  # sign-extend packed 24-bit
            b = np.frombuffer(raw, np.uint8).reshape(-1, 3).astype(np.int32)
            x = (b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16)) << 8 >> 8
        else:
            x = np.frombuffer(raw, {1: np.uint8, 2: '<i2', 4: '<i4'}[width]).astype(np.int64)
            x = x - 128 if width == 1 else x
        self.samples = x.astype(np.int64).reshape(-1, ch)  # integer samples, (frames, channels)
        self.bits = 8 * width


def encode_audio(samples: np.ndarray, bits: int, fmt: str, channels: int) -> np.ndarray:
    """Integer samples of `bits` bits -> bytes of one frame per row, in `fmt`, `channels` wide."""
    if samples.shape[1] != channels:
        samples = (np.repeat(samples[:, :1], channels, axis=1) if samples.shape[1] == 1
                   else samples.sum(axis=1, keepdims=True) // samples.shape[1])
    if fmt == 'F32LE':
        out = (samples / float(2 ** (bits - 1))).astype('<f4')
    else:
        target = SAMPLE_BITS[fmt]
        v = samples << (target - bits) if target >= bits else samples >> (bits - target)
        out = v.astype('<i4') if target >= 24 else v.astype('<i2')
        if target == 24:
            out = out.view(np.uint8).reshape(-1, channels, 4)[:, :, :3]
    return np.ascontiguousarray(out).view(np.uint8).reshape(len(samples), -1)


def decode_image(path: Path, mode: str):
    try:
        from PIL import Image  # only needed for re-encoded images
    except ImportError:
        sys.exit('--image png/rgb8/bgr8/mono8 decode the JPEGs with Pillow: pip install pillow')
    return Image.open(path).convert(mode)


# ---------------------------------------------------------------- message streams
# Each stream yields (stamp_ns, topic key, message) in time order; write_bag merges them.


def image_stream(b: Bundle, a):
    for k, (ns, path) in enumerate(b.frames):
        if a.image == 'jpeg':
            msg = T['sensor_msgs/msg/CompressedImage'](
                header=header(ns, CAMERA_FRAME), format=a.format_string or 'jpeg',
                data=np.frombuffer(path.read_bytes(), np.uint8))
        elif a.image == 'png':
            buf = BytesIO()
            decode_image(path, 'RGB').save(buf, format='PNG')
            msg = T['sensor_msgs/msg/CompressedImage'](
                header=header(ns, CAMERA_FRAME), format=a.format_string or 'png',
                data=np.frombuffer(buf.getvalue(), np.uint8))
        else:
            img = np.asarray(decode_image(path, 'L' if a.image == 'mono8' else 'RGB'))
            if a.image == 'bgr8':
                img = img[:, :, ::-1]
            h, w = img.shape[:2]
            msg = T['sensor_msgs/msg/Image'](
                header=header(ns, CAMERA_FRAME), height=h, width=w, encoding=a.image,
                is_bigendian=0, step=w * (1 if a.image == 'mono8' else 3),
                data=np.ascontiguousarray(img).reshape(-1))
        yield ns, 'image', msg
        if a.two_image_topics:
            yield ns, 'image2', msg
        if k == 0 or (a.camera_info_every and k % a.camera_info_every == 0):
            yield ns, 'camera_info', camera_info(b, ns)


def camera_info(b: Bundle, ns: int):
    c = b.manifest['camera']
    fx, fy, cx, cy = (float(c[k]) for k in ('fx', 'fy', 'cx', 'cy'))
    return T['sensor_msgs/msg/CameraInfo'](
        header=header(ns, CAMERA_FRAME), height=c['height'], width=c['width'],
        distortion_model='plumb_bob',
        d=np.array(c.get('distortion') or [0.0] * 5, dtype=float),
        k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=float),
        r=np.eye(3).reshape(-1),
        p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=float),
        binning_x=0, binning_y=0, roi=T['sensor_msgs/msg/RegionOfInterest'](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def audio_stream(b: Bundle, a):
    ch = a.channels or b.samples.shape[1]
    data = encode_audio(b.samples, b.bits, a.sample_format, ch)
    t0 = b.audio_start_ns
    yield t0, 'audio_info', T['audio_common_msgs/msg/AudioInfo'](
        channels=ch, sample_rate=b.rate, sample_format=a.sample_format_string or a.sample_format,
        bitrate=b.rate * ch * SAMPLE_BITS[a.sample_format], coding_format='wave')
    step = max(1, round(a.audio_chunk_s * b.rate))
    for i in range(0, len(data), step):
        ns = t0 + i * NS // b.rate
        chunk = T['audio_common_msgs/msg/AudioData'](data=data[i:i + step].reshape(-1))
        if a.audio_msg == 'stamped':
            chunk = T['audio_common_msgs/msg/AudioDataStamped'](
                header=header(ns, 'microphone'), audio=chunk)
        yield ns, 'audio', chunk


def tf_static_stream(b: Bundle, a, t_ns: int):
    bc = b.manifest['camera']['base_to_camera']
    t, q = np.array(bc['translation'], float), np.array(bc['rotation_xyzw'], float)
    if a.no_tf_static_camera:
        links = [tf_msg(t_ns, 'base_link', 'imu_link', (np.zeros(3), np.array([0, 0, 0, 1.0])))]
    elif a.camera_chain:  # a translation-only link, then a rotation-only link: composes exactly
        links = [tf_msg(t_ns, 'base_link', 'camera_link', (t, np.array([0, 0, 0, 1.0]))),
                 tf_msg(t_ns, 'camera_link', CAMERA_FRAME, (np.zeros(3), q))]
    else:
        links = [tf_msg(t_ns, 'base_link', CAMERA_FRAME, (t, q))]
    yield t_ns, 'tf_static', tf_list(*links)


def map_odom_samples(b: Bundle):
    first, last = b.poses[0][0], b.poses[-1][0]
    times = list(range(first, last, NS)) + [last]
    return [(ns, map_to_odom((ns - first) / NS)) for ns in times]


def tf_stream(b: Bundle, a):
    if a.tf_chain == 'map-odom-base' or a.no_world:
        mo = map_odom_samples(b)
        odom = [(ns, 'odom_base', compose(invert(interp(mo, ns)), pose)) for ns, pose in b.poses]
        events = [(ns, 'map_odom', pose) for ns, pose in mo] + ([] if a.no_world else odom)
    else:
        parent = a.tf_chain.split('-')[0]
        events = [(ns, parent + '_base', pose) for ns, pose in b.poses]
    frames = {'map_odom': ('map', 'odom'), 'odom_base': ('odom', 'base_link'),
              'map_base': ('map', 'base_link')}
    for ns, kind, pose in sorted(events, key=lambda e: e[0]):
        yield ns, 'tf', tf_list(tf_msg(ns, *frames[kind], pose))


def delayed(stream, a):
    """Log time = stamp + --log-delay-ms, as a recorder receives messages late; plain AudioData
    (and its AudioInfo) keep log time = stamp, as their log time is the audio's only clock."""
    for ns, key, msg in stream:
        late = a.audio_msg == 'stamped' or key not in ('audio', 'audio_info')
        yield ns + (round(a.log_delay_ms * 1e6) if late else 0), key, msg


# ---------------------------------------------------------------- writing


def topics(a):
    img = ('/camera/image_raw/compressed', 'sensor_msgs/msg/CompressedImage') \
        if a.image in ('jpeg', 'png') else ('/camera/image_raw', 'sensor_msgs/msg/Image')
    stamped = a.audio_msg == 'stamped'
    return {
        'image': img,
        'image2': (img[0].replace('/camera/', '/camera2/', 1), img[1]),
        'camera_info': ('/camera/camera_info', 'sensor_msgs/msg/CameraInfo'),
        'audio_info': ('/audio/audio_info', 'audio_common_msgs/msg/AudioInfo'),
        'audio': ('/audio/audio_stamped' if stamped else '/audio/audio',
                  'audio_common_msgs/msg/AudioDataStamped' if stamped
                  else 'audio_common_msgs/msg/AudioData'),
        'tf_static': ('/tf_static', 'tf2_msgs/msg/TFMessage'),
        'tf': ('/tf', 'tf2_msgs/msg/TFMessage'),
    }


LATCHED = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
              QosTime(0, 0), QosTime(0, 0), QosLiveliness.AUTOMATIC, QosTime(0, 0), False)


def write_bag(bundle: Path, out: Path, a) -> Path:
    """Write the rosbag2 folder `out`; returns the path of its .mcap file."""
    b = Bundle(bundle)
    streams = [image_stream(b, a), tf_stream(b, a)]
    if not a.no_audio:
        streams.append(audio_stream(b, a))
    t_first = min([b.frames[0][0], b.poses[0][0]] + ([] if a.no_audio else [b.audio_start_ns]))
    streams.insert(0, tf_static_stream(b, a, t_first))
    streams = [delayed(st, a) for st in streams]

    writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
    if a.compression != 'none':
        # rosbags' MCAP storage compresses chunks in CompressionMode.STORAGE, always with zstd.
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    if a.compression == 'lz4':
        # rosbags 0.11.9 has no lz4 option; its McapWriter takes the chunk compressor and the
        # name it records from these two attributes (MCAP's "lz4" is the LZ4 frame format).
        import lz4.frame

        writer.storage.compression, writer.storage.compressor = 'lz4', lz4.frame.compress
    names, conns = topics(a), {}
    try:
        for ns, key, msg in heapq.merge(*streams, key=lambda e: e[0]):
            if key not in conns:
                topic, msgtype = names[key]
                qos = [LATCHED] if key == 'tf_static' else []
                conns[key] = writer.add_connection(topic, msgtype, typestore=TS,
                                                   offered_qos_profiles=qos)
            writer.write(conns[key], ns, TS.serialize_cdr(msg, names[key][1]))
    except BaseException:
        writer.abort()
        shutil.rmtree(out, ignore_errors=True)
        raise
    writer.close()
    return out / f'{out.name}.mcap'


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('bundle', type=Path, help='recording bundle folder (terrasense-recording/1)')
    p.add_argument('--out', type=Path, help='rosbag2 folder to create (must not exist)')
    p.add_argument('--single-mcap', type=Path, help='also copy the bag\'s .mcap file here')
    p.add_argument('--force', action='store_true', help='replace --out / --single-mcap')
    p.add_argument('--compression', choices=['none', 'zstd', 'lz4'], default='none',
                   help='MCAP chunk compression')
    p.add_argument('--image', choices=['jpeg', 'png', 'rgb8', 'bgr8', 'mono8'], default='jpeg')
    p.add_argument('--format-string', help='CompressedImage.format instead of "jpeg"/"png"')
    p.add_argument('--camera-info-every', type=int, default=100,
                   help='repeat CameraInfo every N frames (0: only at the first frame)')
    p.add_argument('--audio-msg', choices=['stamped', 'plain'], default='stamped')
    p.add_argument('--sample-format', choices=list(SAMPLE_BITS), default='S16LE')
    p.add_argument('--channels', type=int, choices=[1, 2], help='default: the WAV\'s')
    p.add_argument('--audio-chunk-s', type=float, default=0.1)
    p.add_argument('--log-delay-ms', type=float, default=0.0,
                   help='log time = header stamp + this (not for plain AudioData)')
    p.add_argument('--camera-chain', action='store_true',
                   help='/tf_static as base_link -> camera_link -> camera_optical_frame')
    p.add_argument('--tf-chain', choices=['map-odom-base', 'odom-base', 'map-base'],
                   default='map-odom-base')
    bad = p.add_argument_group('bad bags, for rejection tests')
    bad.add_argument('--two-image-topics', action='store_true',
                     help='also write the frames on /camera2/...')
    bad.add_argument('--no-audio', action='store_true')
    bad.add_argument('--sample-format-string', help='AudioInfo.sample_format to write, e.g. U8')
    bad.add_argument('--no-tf-static-camera', action='store_true',
                     help='/tf_static holds base_link -> imu_link only')
    bad.add_argument('--no-world', action='store_true', help='/tf holds map -> odom only')
    p.add_argument('--self-check', action='store_true',
                   help='write a matrix of bags from BUNDLE into a temp folder and verify them')
    a = p.parse_args(argv)
    if not a.self_check and not (a.out or a.single_mcap):
        p.error('give --out and/or --single-mcap')
    return a


def main(argv=None):
    a = parse_args(argv)
    if a.self_check:
        from check_bag import self_check  # scripts/check_bag.py

        return self_check(a.bundle)
    for path in (a.out, a.single_mcap):
        if path is not None and path.exists():
            if not a.force:
                sys.exit(f'{path} exists (use --force)')
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    with tempfile.TemporaryDirectory() as tmp:
        out = a.out or Path(tmp) / a.single_mcap.stem
        mcap = write_bag(a.bundle, out, a)
        if a.single_mcap:
            a.single_mcap.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(mcap, a.single_mcap)
    print(*(p for p in (a.out, a.single_mcap) if p))
    return 0


if __name__ == '__main__':
    sys.exit(main())
