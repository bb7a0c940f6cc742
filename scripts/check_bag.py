#!/usr/bin/env python3
"""Read bags written by bag_from_bundle.py back with rosbags' AnyReader and check them
against their bundle: every message deserialises, counts and stamps match the bundle, the
/tf chain composes to poses.tum, /tf_static to base_to_camera, and the audio bytes decode
back to the WAV's samples.

    check_bag.py BUNDLE          # = bag_from_bundle.py --self-check BUNDLE
    check_bag.py --counts BAG    # deserialise every message of any bag, print {topic: count}
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

import bag_from_bundle as bfb

CDR_LE = b'\x00\x01\x00\x00'  # CDR encapsulation header: little-endian plain CDR, options 0


def pose_of(tf):
    t, r = tf.transform.translation, tf.transform.rotation
    return np.array([t.x, t.y, t.z]), np.array([r.x, r.y, r.z, r.w])


def pose_error(a, b):
    """(metres, radians) between two poses."""
    d = bfb.qmul(bfb.qconj(bfb.qnorm(a[1])), bfb.qnorm(b[1]))  # atan2: exact near 0, unlike acos
    return float(np.linalg.norm(a[0] - b[0])), 2 * np.arctan2(np.linalg.norm(d[:3]), abs(d[3]))


def read(bag: Path):
    """{topic: [(log_ns, msgtype, msg)]}, checking every message's CDR header on the way."""
    out = {}
    with AnyReader([bag], default_typestore=bfb.TS) as reader:
        for conn, log_ns, raw in reader.messages():
            assert bytes(raw[:4]) == CDR_LE, (conn.topic, bytes(raw[:4]))
            out.setdefault(conn.topic, []).append(
                (log_ns, conn.msgtype, reader.deserialize(raw, conn.msgtype)))
    return out


def ns_of(h):
    return h.stamp.sec * bfb.NS + h.stamp.nanosec


def check(bag: Path, bundle: Path, a) -> dict:
    b = bfb.Bundle(bundle)
    msgs = read(bag)
    names = bfb.topics(a)
    want = {names[k][0] for k in ('image', 'camera_info', 'tf_static', 'tf')}
    want |= {names['image2'][0]} if a.two_image_topics else set()
    want |= set() if a.no_audio else {names['audio'][0], names['audio_info'][0]}
    assert set(msgs) == want, (sorted(msgs), sorted(want))
    for topic, lst in msgs.items():
        assert [m[1] for m in lst] == [dict(names.values())[topic]] * len(lst), topic

    # images: one per frames.csv row, header stamp = log time = frame time
    delay = round(a.log_delay_ms * 1e6)
    imgs = msgs[names['image'][0]]
    assert [m[0] for m in imgs] == [ns + delay for ns, _ in b.frames]
    assert all(ns_of(m.header) == ns - delay and m.header.frame_id == bfb.CAMERA_FRAME
               for ns, _, m in imgs)
    for (_, _, m), (_, path) in zip(imgs, b.frames):
        if a.image == 'jpeg':
            assert m.format == 'jpeg' and m.data.tobytes() == path.read_bytes()
            continue
        ref = np.asarray(bfb.decode_image(path, 'L' if a.image == 'mono8' else 'RGB'))
        if a.image == 'png':
            from PIL import Image
            from io import BytesIO

            got = np.asarray(Image.open(BytesIO(m.data.tobytes())).convert('RGB'))
            assert m.format == 'png'
        else:
            ref = ref[:, :, ::-1] if a.image == 'bgr8' else ref
            assert (m.encoding, m.is_bigendian, m.step) == (a.image, 0, m.width * ref[0, 0].size)
            got = m.data.reshape(ref.shape)
        assert np.array_equal(got, ref), path

    c = b.manifest['camera']
    for _, _, ci in msgs[names['camera_info'][0]]:
        assert (ci.width, ci.height, ci.distortion_model) == (c['width'], c['height'], 'plumb_bob')
        assert ci.header.frame_id == bfb.CAMERA_FRAME
        assert list(ci.k) == [c['fx'], 0, c['cx'], 0, c['fy'], c['cy'], 0, 0, 1]
        assert list(ci.p) == [c['fx'], 0, c['cx'], 0, 0, c['fy'], c['cy'], 0, 0, 0, 1, 0]
        assert list(ci.d) == list(c['distortion']) and list(ci.r) == list(np.eye(3).ravel())

    # /tf_static: base_link -> ... -> camera_optical_frame composes to base_to_camera
    links = {t.child_frame_id: (t.header.frame_id, pose_of(t))
             for _, _, m in msgs['/tf_static'] for t in m.transforms}
    if a.no_tf_static_camera:
        assert bfb.CAMERA_FRAME not in links
    else:
        frame, pose = bfb.CAMERA_FRAME, (np.zeros(3), np.array([0, 0, 0, 1.0]))
        while frame != 'base_link':
            frame, link = links[frame]
            pose = bfb.compose(link, pose)
        bc = c['base_to_camera']
        ref = (np.array(bc['translation']), np.array(bc['rotation_xyzw']))
        assert max(pose_error(pose, ref)) < 1e-12, pose_error(pose, ref)

    # /tf: the chain to base_link, at each last-link stamp, is the TUM pose
    by_link = {}
    for log_ns, _, m in msgs['/tf']:
        for t in m.transforms:
            assert ns_of(t.header) == log_ns - delay
            by_link.setdefault((t.header.frame_id, t.child_frame_id), []).append(
                (ns_of(t.header), pose_of(t)))
    chain = {'map-odom-base': ('map', 'odom'), 'odom-base': ('odom',),
             'map-base': ('map',)}[a.tf_chain]
    if a.no_world:
        assert set(by_link) == {('map', 'odom')}
        err = (0.0, 0.0)
    else:
        last = by_link[(chain[-1], 'base_link')]
        assert [ns for ns, _ in last] == [ns for ns, _ in b.poses]
        world = by_link.get(('map', 'odom')) if len(chain) == 2 else None
        errs = []
        for (ns, link), (_, tum) in zip(last, b.poses):
            pose = bfb.compose(bfb.interp(world, ns), link) if world else link
            errs.append(pose_error(pose, tum))
        err = tuple(np.max(errs, axis=0))
        assert err[0] < 1e-9 and err[1] < 1e-9, err
        if world:  # map -> odom is not the identity and spans the drive
            assert world[0][0] == b.poses[0][0] and world[-1][0] == b.poses[-1][0]
            assert np.linalg.norm(world[0][1][0]) > 1.0

    if not a.no_audio:
        check_audio(b, a, msgs[names['audio_info'][0]], msgs[names['audio'][0]])
    counts = {t: len(v) for t, v in msgs.items()}
    meta = (bag / 'metadata.yaml') if bag.is_dir() else None
    if meta:
        from ruamel.yaml import YAML

        info = YAML(typ='safe').load(meta.read_text())['rosbag2_bagfile_information']
        assert {t['topic_metadata']['name']: t['message_count']
                for t in info['topics_with_message_count']} == counts
    mcap = check_with_mcap(next(bag.glob('*.mcap')) if bag.is_dir() else bag, counts,
                           a.compression)
    return {'counts': counts, 'tf_error_m_rad': err, 'mcap_checked': mcap}


def check_audio(b, a, info, chunks):
    ch = a.channels or b.samples.shape[1]
    fmt = a.sample_format
    delay = round(a.log_delay_ms * 1e6) if a.audio_msg == 'stamped' else 0
    assert len(info) == 1 and info[0][0] == b.audio_start_ns + delay
    i = info[0][2]
    assert (i.channels, i.sample_rate, i.coding_format) == (ch, b.rate, 'wave')
    assert i.sample_format == (a.sample_format_string or fmt)
    assert i.bitrate == b.rate * ch * bfb.SAMPLE_BITS[fmt]
    frame_bytes = ch * (3 if fmt == 'S24LE' else bfb.SAMPLE_BITS[fmt] // 8)
    done, parts = 0, []
    for log_ns, _, m in chunks:  # contiguous: each stamp is start + samples so far / rate
        assert log_ns == b.audio_start_ns + done * bfb.NS // b.rate + delay
        if a.audio_msg == 'stamped':
            assert ns_of(m.header) == log_ns - delay
            m = m.audio
        data = m.data.tobytes()
        assert len(data) % frame_bytes == 0
        done += len(data) // frame_bytes
        parts.append(data)
    raw = b''.join(parts)
    if fmt == 'S24LE':
        u = np.frombuffer(raw, np.uint8).reshape(-1, 3).astype(np.int32)
        got = ((u[:, 0] | (u[:, 1] << 8) | (u[:, 2] << 16)) << 8 >> 8) / 2.0**23
    elif fmt == 'F32LE':
        got = np.frombuffer(raw, '<f4').astype(float)
    else:
        got = np.frombuffer(raw, {'S16LE': '<i2', 'S32LE': '<i4'}[fmt]) / 2.0 ** (
            bfb.SAMPLE_BITS[fmt] - 1)
    got = got.reshape(-1, ch)
    ref = b.samples / 2.0 ** (b.bits - 1)
    ref = np.repeat(ref, ch, axis=1) if ref.shape[1] == 1 else ref
    quantum = 2.0 ** -(min(b.bits, 24 if fmt == 'F32LE' else bfb.SAMPLE_BITS[fmt]) - 1)
    assert got.shape == ref.shape, (got.shape, ref.shape)
    assert np.max(np.abs(got - ref)) <= quantum, np.max(np.abs(got - ref))


def check_with_mcap(path: Path, counts: dict, compression: str):
    """Second opinion from the `mcap` package, when it is installed."""
    try:
        from mcap.reader import make_reader
    except ImportError:
        return False
    with open(path, 'rb') as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        got = {}
        for _, channel, _ in r.iter_messages():
            got[channel.topic] = got.get(channel.topic, 0) + 1
    assert got == counts
    comp = {'none': '', 'zstd': 'zstd', 'lz4': 'lz4'}[compression]
    assert {c.compression for c in summary.chunk_indexes} == {comp}
    return True


MATRIX = [
    [],
    ['--compression', 'zstd', '--image', 'png', '--audio-msg', 'plain'],
    ['--compression', 'lz4', '--image', 'rgb8', '--sample-format', 'F32LE', '--channels', '2'],
    ['--compression', 'zstd', '--image', 'bgr8', '--sample-format', 'S24LE', '--camera-chain'],
    ['--image', 'mono8', '--sample-format', 'S32LE', '--tf-chain', 'odom-base',
     '--log-delay-ms', '15'],
    ['--compression', 'lz4', '--tf-chain', 'map-base', '--audio-msg', 'plain', '--channels', '2',
     '--sample-format', 'S24LE', '--audio-chunk-s', '0.0337', '--log-delay-ms', '7.5'],
    ['--two-image-topics', '--no-tf-static-camera', '--sample-format-string', 'U8'],
    ['--no-audio', '--no-world', '--compression', 'zstd'],
]


def self_check(bundle: Path) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        for k, opts in enumerate(MATRIX):
            out = Path(tmp) / f'bag{k}'
            a = bfb.parse_args([str(bundle), '--out', str(out), *opts])
            mcap = bfb.write_bag(bundle, out, a)
            res = check(out, bundle, a)
            if k == 0:  # the single .mcap, without its folder, reads the same
                assert check(mcap, bundle, a)['counts'] == res['counts']
            print(f'ok  {" ".join(opts) or "(defaults)"}\n    {mcap.stat().st_size} bytes, '
                  f'tf error {res["tf_error_m_rad"][0]:.1e} m {res["tf_error_m_rad"][1]:.1e} rad, '
                  f'mcap package {"agrees" if res["mcap_checked"] else "not installed"}, '
                  f'{res["counts"]}', flush=True)
    return 0


def counts(bag: Path) -> int:
    """Prints the message count per topic as JSON, every message deserialised on the way: how
    the tests check that bags the project writes read in an independent reader."""
    import json
    print(json.dumps({topic: len(lst) for topic, lst in sorted(read(bag).items())}))
    return 0


if __name__ == '__main__':
    if sys.argv[1] == '--counts':
        sys.exit(counts(Path(sys.argv[2])))
    sys.exit(self_check(Path(sys.argv[1])))
