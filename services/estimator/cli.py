"""``tagvio estimate``: run any estimator over recorded detections (CSV or MCAP).

    tagvio estimate --map MAP --camera CAM --detections FILE --estimator NAME --out poses.csv
    tagvio estimate import-tagslam FOLDER OUT      # TagSLAM test -> map, camera, CSV, reference
    tagvio estimate compare poses.csv reference.csv [--json]

CSV input: header ``stamp_ns,tag_id,c0x,c0y,c1x,c1y,c2x,c2y,c3x,c3y`` (raw pixel corners,
OpenCV pixel convention, the C library's corner order), rows of one frame share stamp_ns.
Each frame runs the same core as the live service: corners -> undistort -> IPPE per tag
(services.estimator.detections) -> the estimator. MCAP input: the ``tagvio.Detections/1``
messages of every channel whose topic ends in ``/detections`` (msgpack payloads), the
latest ``tagvio.Odometry/1`` on ``.../ekf/odometry`` as EKF input and, without --camera,
the first ``tagvio.CameraInfo/1`` in the file.

Without ``--vehicle`` (or seed extrinsics in ``--config``) the body is the camera.
Output header: ``stamp_ns,x,y,z,qw,qx,qy,qz,var_x,var_y,var_z,var_rx,var_ry,var_rz,n_used,quality``;
a frame without a pose keeps its row with the pose fields empty, and the end of the run
prints those frames counted by reason (no tag, jump held, rejected, ...). ``--independent``
resets the estimator before every frame (no jump gate, motion prior or quarantine): the
switch for unrelated views, such as a benchmark set, which the jump gate would mostly hold.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import gc
import json
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from services.estimator.detections import make_assembler
from services.estimator.factory import make_estimator, method_names
from tagvio.camera_model import CameraModel, load_camera
from tagvio.errors import TagvioError
from tagvio.tagmap import TagMap, load_map

POSE_HEADER = [
    "stamp_ns",
    "x",
    "y",
    "z",
    "qw",
    "qx",
    "qy",
    "qz",
    "var_x",
    "var_y",
    "var_z",
    "var_rx",
    "var_ry",
    "var_rz",
    "n_used",
    "quality",
]
CSV_HEADER = ["stamp_ns", "tag_id", "c0x", "c0y", "c1x", "c1y", "c2x", "c2y", "c3x", "c3y"]


class InputError(TagvioError):
    """A detections file that cannot be read."""


def read_corner_csv(path: Path) -> Iterator[tuple[int, list[tuple[int, np.ndarray]]]]:
    """Frames (stamp_ns, [(tag_id, corners (4, 2))]) of a corner CSV, in file order."""
    try:
        f = path.open(newline="")
    except OSError as err:
        raise InputError(f"{path}: cannot read: {err.strerror}") from err
    with f:
        reader = csv.reader(f)
        head = next(reader, None)
        if head is None or [h.strip() for h in head[: len(CSV_HEADER)]] != CSV_HEADER:
            raise InputError(f"{path}: expected the header {','.join(CSV_HEADER)}")
        cur: int | None = None
        tags: list[tuple[int, np.ndarray]] = []
        for n, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                stamp = int(row[0])
                tid = int(row[1])
                c = np.array([float(v) for v in row[2:10]]).reshape(4, 2)
            except (ValueError, IndexError) as err:
                raise InputError(f"{path}:{n}: bad row: {err}") from err
            if not np.all(np.isfinite(c)):
                raise InputError(f"{path}:{n}: non-finite corner")
            if cur is not None and stamp != cur:
                yield cur, tags
                tags = []
            cur = stamp
            tags.append((tid, c))
        if cur is not None:
            yield cur, tags


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """The cyclic garbage collector off for the block, then the objects it made frozen.

    Frozen: moved out of the collector's generations, so that re-enabling it does not run
    one full collection over them all (5 s for 6000 messages); reference counting still
    frees them.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was:
            gc.enable()


def read_mcap(
    path: Path, det_interval_ns: int = 0
) -> tuple[list[tuple[str, dict[str, Any]]], CameraModel | None]:
    """(("det" | "ekf", message) in log-time order, first CameraInfo camera) of a recording.

    ``det_interval_ns``: a Detections logged sooner than this after the last one kept is
    skipped undecoded (decoding is most of the read: ~1.5 ms for a 35-tag message).
    """
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    from tagvio import wire
    from tagvio.errors import WireError

    events: list[tuple[int, str, dict[str, Any]]] = []
    camera = None
    last_det = -(2**63)
    try:
        f = path.open("rb")
    except OSError as err:
        raise InputError(f"{path}: cannot read: {err.strerror}") from err
    # the decoded messages are many small lists (a 35-tag Detections is ~2k objects): the
    # cyclic collector rescanning them all made decoding 3x slower (4.5 s against 1.5 s for
    # 1200 messages, measured); they hold no cycles, so it pauses while they are read
    with f, _gc_paused():
        # linear read: a recording without footer (recorder killed) is fine up to its torn tail
        it = NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False)
        n = 0
        while True:
            try:
                _schema, channel, message = next(it)
            except StopIteration:
                break
            except (McapError, EOFError, ValueError, OSError) as err:
                if n == 0:
                    raise InputError(f"{path}: not a readable MCAP file: {err}") from err
                break
            n += 1
            topic = channel.topic
            if topic.endswith("/detections"):
                if message.log_time - last_det < det_interval_ns:
                    continue
                kind, expect = "det", "tagvio.Detections/1"
            elif topic.endswith("/ekf/odometry"):
                kind, expect = "ekf", "tagvio.Odometry/1"
            elif topic.endswith("/info") and camera is None:
                kind, expect = "info", "tagvio.CameraInfo/1"
            else:
                continue
            try:
                msg = wire.decode(message.data, expect)
            except WireError:
                continue
            if kind == "info":
                camera = CameraModel.from_message(msg)
                continue
            if kind == "det":
                last_det = message.log_time
            events.append((message.log_time, kind, msg))
    events.sort(key=lambda e: e[0])
    return [(k, m) for _, k, m in events], camera


def pose_row(msg: dict[str, Any]) -> list[Any]:
    """One output row of a VisionPose."""
    if not msg["valid"]:
        return [msg["stamp_ns"], *[""] * 13, msg["n_used"], msg["quality"]]
    cov = np.asarray(msg["cov"]).reshape(6, 6)
    vals = [*msg["p"], *msg["q"], *np.diag(cov)]
    return [msg["stamp_ns"], *[f"{float(v):.9g}" for v in vals], msg["n_used"], msg["quality"]]


def estimates(
    *,
    tag_map: TagMap,
    camera: CameraModel | None,
    detections: Path,
    estimator: str | dict[str, Any],
    T_BC: np.ndarray | None = None,
    params: dict[str, Any] | None = None,
    independent: bool = False,
) -> Iterator[tuple[dict[str, Any], list[str], float]]:
    """(VisionPose, the estimator's flags, compute ms) per frame of a CSV or MCAP file, in order.

    ``independent``: the estimator is reset before every frame and its jump gate is off, so
    nothing temporal (jump gate, start-up consensus, motion prior, quarantine, FIR, previous
    pose) links the frames: for unrelated views.
    """
    is_mcap = detections.suffix.lower() == ".mcap"
    events: list[tuple[str, dict[str, Any]]] = []
    if is_mcap:
        events, cam_rec = read_mcap(detections)
        camera = camera or cam_rec
    elif camera is None:
        raise InputError("a CSV of raw corners needs --camera (to undistort and solve each tag)")
    if independent:  # (spec params win over params: the switch goes into both)
        off = {"jump_gate_m": 0.0, "jump_gate_rad": 0.0}
        params = {**(params or {}), **off}
        if isinstance(estimator, dict):
            estimator = {**estimator, "params": {**(estimator.get("params") or {}), **off}}
    est = make_estimator(estimator, tag_map, T_BC, camera, params)
    inner = getattr(est, "inner", est)
    ekf: dict[str, Any] | None = None
    if is_mcap:
        it: Iterator[tuple[str, dict[str, Any]]] = iter(events)
    else:
        assert camera is not None
        assemble = make_assembler(tag_map, camera)
        it = (
            ("det", assemble(stamp, tags, i)) for i, (stamp, tags) in enumerate(read_corner_csv(detections))
        )
    for kind, msg in it:
        if kind == "ekf":
            ekf = msg
            continue
        if independent:
            est.reset()
        res = est.update(msg, ekf)
        yield res, list(getattr(inner, "last_flags", [])), float(res["compute_ms"])


_NO_POSE_FLAGS = (
    ("no_camera", "no camera model"),
    ("jump_held", "jump held"),
    ("no_consensus", "no start-up consensus"),
    ("contested_start", "contested start-up"),
    ("ambiguous_no_prior", "ambiguous lone tag"),
    ("no_consistent_tags", "rejected"),
)


def no_pose_reason(vp: dict[str, Any], flags: list[str]) -> str:
    """Why a frame gave no pose, in a few words (the counts ``tagvio estimate`` prints)."""
    if int(vp.get("n_tags", 0)) == 0:
        return "no tag"
    cands = vp.get("candidates") or []
    if not cands:
        return "no map tag with a pose"
    for flag, why in _NO_POSE_FLAGS:
        if flag in flags:
            return why
    if all("quarantined" in c.get("reason", "") for c in cands):
        return "quarantined tags only"
    return "rejected"


def run_estimate(
    *,
    tag_map: TagMap,
    camera: CameraModel | None,
    detections: Path,
    estimator: str | dict[str, Any],
    out: Path,
    T_BC: np.ndarray | None = None,
    params: dict[str, Any] | None = None,
    independent: bool = False,
) -> dict[str, Any]:
    """Run ``estimator`` over a CSV or MCAP file and write poses.csv; returns a summary.

    The summary's ``no_pose`` counts the frames without a pose by :func:`no_pose_reason`.
    """
    frames = valid = 0
    ms: list[float] = []
    no_pose: Counter[str] = Counter()
    name = ""
    stream = estimates(
        tag_map=tag_map, camera=camera, detections=detections, estimator=estimator,
        T_BC=T_BC, params=params, independent=independent,
    )  # fmt: skip
    with out.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(POSE_HEADER)
        for res, flags, compute_ms in stream:
            frames += 1
            name = res["estimator"]
            if res["valid"]:
                valid += 1
            else:
                no_pose[no_pose_reason(res, flags)] += 1
            ms.append(compute_ms)
            w.writerow(pose_row(res))
    return {
        "frames": frames,
        "poses": valid,
        "estimator": name,
        "compute_ms_p50": float(np.median(ms)) if ms else 0.0,
        "no_pose": dict(no_pose.most_common()),
        "out": str(out),
    }


def read_poses(path: Path) -> dict[int, np.ndarray]:
    """{stamp_ns: [x, y, z, qw, qx, qy, qz]} of a poses.csv or reference.csv (empty rows skipped)."""
    out: dict[int, np.ndarray] = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if row.get("x", "") == "":
                continue
            out[int(row["stamp_ns"])] = np.array(
                [float(row[k]) for k in ("x", "y", "z", "qw", "qx", "qy", "qz")]
            )
    return out


def compare(poses: Path, reference: Path) -> dict[str, Any]:
    """Position/rotation error statistics of poses against a reference, by equal stamps."""
    from tagvio.geometry import quat_angle

    est = read_poses(poses)
    with poses.open(newline="") as f:
        n_frames = sum(1 for _ in csv.DictReader(f))
    ref = read_poses(reference)
    common = sorted(set(est) & set(ref))
    if not common:
        return {"frames": n_frames, "matched": 0}
    e = np.array([np.linalg.norm(est[s][:3] - ref[s][:3]) for s in common])
    r = np.degrees([quat_angle(est[s][3:], ref[s][3:]) for s in common])
    ref_frames = len(set(ref))
    return {
        "frames": n_frames,
        "reference_frames": ref_frames,
        "matched": len(common),
        "availability": len(common) / ref_frames,
        "pos_mm": {
            "p50": float(np.percentile(e, 50) * 1e3),
            "p95": float(np.percentile(e, 95) * 1e3),
            "max": float(e.max() * 1e3),
            "rmse": float(np.sqrt(np.mean(e * e)) * 1e3),
        },
        "rot_deg": {
            "p50": float(np.percentile(r, 50)),
            "p95": float(np.percentile(r, 95)),
            "max": float(r.max()),
        },
    }


def _compare_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="tagvio estimate compare", description="error of poses.csv against a reference"
    )
    ap.add_argument("poses")
    ap.add_argument("reference", help="CSV with stamp_ns,x,y,z,qw,qx,qy,qz (e.g. from import-tagslam)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    try:
        res = compare(Path(a.poses), Path(a.reference))
    except (OSError, KeyError, ValueError) as err:
        print(f"tagvio estimate compare: {err}", file=sys.stderr)
        return 1
    if a.json:
        print(json.dumps(res, indent=2))
    elif res["matched"] == 0:
        print("no common stamps")
    else:
        pm, rd = res["pos_mm"], res["rot_deg"]
        print(
            f"matched {res['matched']}/{res['reference_frames']} frames; position mm p50 {pm['p50']:.3f} "
            f"p95 {pm['p95']:.3f} max {pm['max']:.3f}; rotation deg p95 {rd['p95']:.4f}"
        )
    return 0 if res["matched"] else 1


def main(argv: list[str]) -> int:
    """Entry point of ``tagvio estimate``."""
    argv = list(argv)
    if argv and argv[0] == "import-tagslam":
        from services.estimator.tagslam import main as import_main

        return import_main(argv[1:])
    if argv and argv[0] == "compare":
        return _compare_main(argv[1:])
    ap = argparse.ArgumentParser(
        prog="tagvio estimate",
        description="re-estimate poses from recorded detections (CSV of raw corners, or MCAP)",
        epilog="also: tagvio estimate import-tagslam FOLDER OUT | tagvio estimate compare POSES REF",
    )
    ap.add_argument("--map", required=True, help="tag map (native or seed YAML)")
    ap.add_argument("--camera", help="camera file (ROS camera_info YAML); MCAP: default its CameraInfo")
    ap.add_argument("--detections", required=True, help="CSV of raw corners or an MCAP recording")
    ap.add_argument(
        "--estimator", default="multitag", help=f"method spec; methods: {', '.join(method_names())}"
    )
    ap.add_argument("--out", required=True, help="poses.csv to write")
    ap.add_argument("--vehicle", help="vehicle preset or file for T_BC (default: body = camera)")
    ap.add_argument("--config", help="estimator config (native or a seed apriltag_virtual_map.yaml)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="estimator parameter")
    ap.add_argument(
        "--independent",
        action="store_true",
        help="unrelated views: every frame solved on its own (no jump gate, motion prior, quarantine)",
    )
    a = ap.parse_args(argv)
    try:
        from services.estimator.service import resolve_T_BC
        from tagvio.config import parse_overrides

        tag_map = load_map(a.map)
        camera = load_camera(a.camera) if a.camera else None
        params: dict[str, Any] = {}
        T_BC = None
        spec: str | dict[str, Any] = a.estimator
        if a.config:
            from services.estimator.config import Config, translate_seed
            from tagvio.config import load_config

            cfg = load_config(Config, a.config, translate=translate_seed, ignore=_seed_ignored())
            params.update(cfg.params)
            if "--estimator" not in argv:
                spec = cfg.estimator
            T_BC = (
                resolve_T_BC(cfg) if (cfg.yaw_cam is not None or cfg.offset_camera_body is not None) else None
            )
        params.update(parse_overrides(a.set))
        if a.vehicle:
            from tagvio.vehicle import load_vehicle

            T_BC = load_vehicle(a.vehicle).T_BC
        res = run_estimate(
            tag_map=tag_map,
            camera=camera,
            detections=Path(a.detections),
            estimator=spec,
            out=Path(a.out),
            T_BC=T_BC,
            params=params,
            independent=a.independent,
        )
    except (TagvioError, OSError) as err:
        print(f"tagvio estimate: {err}", file=sys.stderr)
        return 1
    print(
        f"{res['estimator']}: {res['poses']}/{res['frames']} frames with a pose, "
        f"median {res['compute_ms_p50']:.3f} ms/frame -> {res['out']}"
    )
    if res["no_pose"]:
        why = ", ".join(f"{k} {n}" for k, n in res["no_pose"].items())
        hint = "; unrelated views? --independent" if "jump held" in res["no_pose"] else ""
        print(f"frames without a pose: {res['frames'] - res['poses']} ({why}{hint})")
    return 0


def _seed_ignored() -> frozenset[str]:
    from services.estimator.config import SEED_IGNORED

    return SEED_IGNORED
