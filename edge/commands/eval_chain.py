"""``kinefuse eval chain``: segment orientations of a real 5-segment chain with and without joint
constraints (IMUs at 40 Hz against optical motion capture at 30 Hz; the RING/DIODEM subset in
``../shared/data/ring``, internal benchmarking only).

Steps: read both files; resample the optical quaternions to the IMU times (slerp, NaN where a
neighbour is missing); find the chain order from the marker centroids and each joint's degrees of
freedom from the optical relative rotations (singular values of the relative rotation vectors);
run our filter per IMU; estimate each IMU-to-segment rotation and one common earth-frame offset
(alternating quaternion averages); then run again with the joint constraints of
``edge.orientation.body`` (2-DOF "elbow" form and full hinge form) for the 1-DOF joints, and report
per-segment orientation RMSE and joint-angle RMSE for each variant.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from edge import quat
from edge.orientation import FilterParams, OrientationFilter
from edge.orientation.body import BodyOrientation, Joint
from edge.orientation.calibration import average_quaternion

F64 = np.ndarray


def _load(path: Path) -> tuple[F64, float]:
    rate = float("nan")
    with path.open() as f:
        for line in f:
            if line.startswith("#") and "sampling frequency" in line:
                rate = float(line.split(":")[1])
            if not line.startswith("#"):
                break
    data = np.genfromtxt(path, delimiter=",", skip_header=3)
    if not np.isfinite(rate):
        raise ValueError(f"{path}: no '# sampling frequency' header")
    return data, rate


def resample_quats(q: F64, rate_in: float, t_out: F64) -> F64:
    """Slerp (N, 4) quaternions sampled at ``rate_in`` onto times ``t_out``; NaN near gaps."""
    pos = t_out * rate_in
    i0 = np.clip(np.floor(pos).astype(int), 0, q.shape[0] - 1)
    i1 = np.clip(i0 + 1, 0, q.shape[0] - 1)
    frac = pos - i0
    a, b = q[i0], q[i1]
    ok = np.all(np.isfinite(a), 1) & np.all(np.isfinite(b), 1) & (pos <= q.shape[0] - 1)
    out = np.full((t_out.shape[0], 4), np.nan)
    out[ok] = quat.slerp(a[ok], b[ok], frac[ok])
    return out


def chain_order(centroids: list[F64]) -> list[int]:
    """Order segments along the chain: start at an end (farthest from all) and walk to nearest."""
    n = len(centroids)
    d = np.array([[np.nanmean(np.linalg.norm(centroids[i] - centroids[j], axis=1))
                   for j in range(n)] for i in range(n)])
    start = int(np.argmax(d.sum(1)))
    order = [start]
    while len(order) < n:
        rest = [j for j in range(n) if j not in order]
        order.append(min(rest, key=lambda j: d[order[-1], j]))
    return order


def joint_structure(q_parent: F64, q_child: F64) -> tuple[int, F64, F64]:
    """(degrees of freedom, singular values (rad), principal axis in the parent frame)."""
    rel = quat.mul(quat.conj(q_parent), q_child)
    ok = np.all(np.isfinite(rel), 1)
    rv = quat.to_rotvec(rel[ok])
    sv = np.linalg.svd(rv - rv.mean(0), compute_uv=False) / np.sqrt(rv.shape[0])
    _, _, vt = np.linalg.svd(rv, full_matrices=False)
    axis = vt[0] * np.sign(vt[0] @ rv.mean(0) + 1e-12)
    dof = int(np.sum(sv > 0.1 * sv[0]))
    return dof, sv, axis


def fit_alignment(q_sensor: list[F64], q_ref: list[F64], iters: int = 15) -> tuple[F64, list[F64]]:
    """One earth offset q_E and per-segment mountings q_m with q_ref ~ q_E * q_sensor * q_m."""
    q_e = quat.IDENTITY.copy()
    q_m = [quat.IDENTITY.copy() for _ in q_sensor]
    for _ in range(iters):
        q_m = [average_quaternion(quat.mul(quat.conj(quat.mul(q_e, qs)), qr))
               for qs, qr in zip(q_sensor, q_ref, strict=True)]
        cand = [quat.mul(qr, quat.conj(quat.mul(qs, qm)))
                for qs, qr, qm in zip(q_sensor, q_ref, q_m, strict=True)]
        q_e = average_quaternion(np.concatenate(cand))
    return q_e, q_m


def _rmse_deg(x: F64) -> float:
    x = x[np.isfinite(x)]
    return float(np.degrees(np.sqrt(np.mean(x ** 2)))) if x.size else float("nan")


def joint_angle(q_p: F64, q_c: F64, axis: F64) -> F64:
    """Rotation angle (rad) of the child relative to the parent about ``axis`` (parent frame)."""
    rel = quat.canonical(quat.mul(quat.conj(q_p), q_c))
    return 2.0 * np.arctan2(rel[:, 1:] @ axis, rel[:, 0])


def evaluate(imu: F64, rate: float, q_omc: list[F64], order: list[int],
             joints: list[dict[str, Any]], params: FilterParams, use_mag: bool) -> dict[str, Any]:
    n_seg = len(q_omc)
    names = [f"seg{i + 1}" for i in range(n_seg)]
    dt = 1.0 / rate
    sens = [(imu[:, 9 * s + 3:9 * s + 6], imu[:, 9 * s:9 * s + 3],
             imu[:, 9 * s + 6:9 * s + 9] if use_mag else None) for s in range(n_seg)]
    free = [OrientationFilter(params).run(g, a, m, rate) for g, a, m in sens]
    # IMU-to-segment rotations: each with its own earth offset, so that one segment's heading
    # error cannot leak into another's mounting; the common earth offset is fitted afterwards.
    q_m = [fit_alignment([f], [r])[1][0] for f, r in zip(free, q_omc, strict=True)]
    q_e, _ = fit_alignment_fixed_m(free, q_omc, q_m)
    variants: dict[str, dict[str, Any]] = {}
    hinge_joints = [j for j in joints if j["dof"] <= 2]

    def score(q_sensor: list[F64], label: str) -> None:
        q_e2, _ = fit_alignment_fixed_m(q_sensor, q_omc, q_m)
        seg = [quat.mul(q_e2, quat.mul(qs, qm)) for qs, qm in zip(q_sensor, q_m, strict=True)]
        per_seg = {names[s]: _rmse_deg(quat.angle_between(seg[s], q_omc[s])) for s in range(n_seg)}
        ang = {}
        for j in hinge_joints:
            p, c = j["parent"], j["child"]
            ax = np.asarray(j["axis"])
            est = joint_angle(seg[p], seg[c], ax)
            ref = joint_angle(q_omc[p], q_omc[c], ax)
            err = np.angle(np.exp(1j * (est - ref)))
            ang[f"{names[p]}-{names[c]}"] = _rmse_deg(err)
        variants[label] = {"segment_rmse_deg": per_seg,
                           "mean_segment_rmse_deg": float(np.mean(list(per_seg.values()))),
                           "joint_angle_rmse_deg": ang,
                           "mean_joint_angle_rmse_deg": float(np.mean(list(ang.values())))
                           if ang else float("nan")}

    score(free, "no_constraint")
    for kind in ("elbow", "hinge"):
        js = []
        for j in hinge_joints:
            ax = np.asarray(j["axis"], dtype=float)
            perp = np.cross(ax, [1.0, 0.0, 0.0])
            if np.linalg.norm(perp) < 0.3:
                perp = np.cross(ax, [0.0, 1.0, 0.0])
            perp /= np.linalg.norm(perp)
            # the hinge axis is the same vector in both segment frames (rotation about it)
            child_axis = tuple(perp) if kind == "elbow" else tuple(ax)
            js.append(Joint(names[j["parent"]], names[j["child"]], kind=kind,
                            parent_axis=tuple(ax), child_axis=child_axis, dot=0.0))
        body = BodyOrientation(params, segments=tuple(names), joints=tuple(js))
        for s in range(n_seg):
            body.mounting[names[s]] = q_m[s]
        out = [np.empty((imu.shape[0], 4)) for _ in range(n_seg)]
        for k in range(imu.shape[0]):
            sample = {}
            for s in range(n_seg):
                g, a, m = sens[s]
                sample[names[s]] = (g[k], a[k], m[k] if m is not None else None)
            body.update(sample, dt)
            for s in range(n_seg):
                out[s][k] = body.filters[names[s]].quat
        score(out, f"{kind}_constraint")
    return {"variants": variants, "earth_offset": q_e.tolist(),
            "mountings": [m.tolist() for m in q_m]}


def fit_alignment_fixed_m(q_sensor: list[F64], q_ref: list[F64],
                          q_m: list[F64]) -> tuple[F64, list[F64]]:
    cand = [quat.mul(qr, quat.conj(quat.mul(qs, qm)))
            for qs, qr, qm in zip(q_sensor, q_ref, q_m, strict=True)]
    return average_quaternion(np.concatenate(cand)), q_m


def _elbow_flexion(q_ua: F64, q_fa: F64) -> F64:
    """Elbow angle (rad): between the upper arm's and the forearm's bone directions (-z)."""
    a = quat.rotate(q_ua, np.array([0.0, 0.0, -1.0]))
    b = quat.rotate(q_fa, np.array([0.0, 0.0, -1.0]))
    return np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0))


def evaluate_sim(scenario: str, params: FilterParams, lead_in_s: float = 3.0) -> dict[str, Any]:
    """The simulated rig: the five nodes through :class:`BodyOrientation` (true mountings), with
    and without the elbow constraint; segment and elbow-angle RMSE against the rig's truth."""
    from drivers.sim.rig import Rig
    from edge.types import SEGMENTS, ImuSample

    rig = Rig.from_scenario(scenario)
    truth = rig.imu_truth()
    rng = np.random.default_rng(7)
    per_node: dict[str, list[Any]] = {}
    n_lead: dict[str, int] = {}
    for seg in SEGMENTS:
        samples = rig.imu_samples(seg)
        node, tr = rig.nodes[seg], truth[seg]
        # The clips start in motion; a session starts with the subject standing still. Emulate
        # that with lead_in_s of static samples in the first pose through the node's own errors
        # (offsets, scales, hard/soft iron), so both variants start like a real session.
        dt_ns = int(np.median(np.diff(tr.t_ns)))
        k_lead = max(0, int(lead_in_s * 1e9 / dt_ns))
        acc0 = quat.rotate_inv(tr.sensor_quat[0], np.array([0.0, 0.0, 9.81]))
        lead = []
        for k in range(k_lead):
            t = int(tr.t_ns[0]) - (k_lead - k) * dt_ns
            acc = acc0 * np.asarray(node.acc_scale) + np.asarray(node.acc_offset_mps2)
            gyr = np.asarray(node.gyro_offset_rps)
            mag = tr.mag_ut[0] @ np.asarray(node.soft_iron).T + np.asarray(node.hard_iron_ut)
            lead.append(ImuSample(seg, -1, 0, t, t, (0, 0, 0), (0, 0, 0), (0, 0, 0),
                                  acc + rng.normal(0, 0.02, 3), gyr + rng.normal(0, 0.002, 3),
                                  mag + rng.normal(0, 0.3, 3)))
        per_node[seg] = lead + samples
        n_lead[seg] = k_lead
    merged = sorted(((smp.t_sample_ns, seg, k) for seg, lst in per_node.items()
                     for k, smp in enumerate(lst)))
    mount = {seg: quat.canonical(quat.mul(quat.conj(truth[seg].sensor_quat[0]),
                                          truth[seg].seg_quat[0])) for seg in SEGMENTS}
    # Each node is assumed magnetometer-calibrated at installation (fit_mag_calibration on a
    # figure-of-eight recording); the rig's hidden hard/soft iron stands in for that result.
    mag_cal = {seg: (np.asarray(rig.nodes[seg].hard_iron_ut),
                     np.linalg.inv(np.asarray(rig.nodes[seg].soft_iron))) for seg in SEGMENTS}
    out: dict[str, Any] = {"scenario": scenario, "duration_s": rig.duration_s,
                           "static_lead_in_s": lead_in_s}
    for constrain in (False, True):
        body = BodyOrientation(params, constrain=constrain, mag_calibration=mag_cal)
        body.mounting.update(mount)
        est_all = {seg: np.empty((len(per_node[seg]), 4)) for seg in SEGMENTS}
        sens_all = {seg: np.empty((len(per_node[seg]), 4)) for seg in SEGMENTS}
        ua_all = {side: np.empty((len(per_node[f"{side}_forearm"]), 4))
                  for side in ("left", "right")}
        for _, seg, k in merged:
            body.update_imu(seg, per_node[seg][k])
            est_all[seg][k] = body.segment_quat(seg)
            sens_all[seg][k] = body.filters[seg].quat
            if seg.endswith("_forearm"):
                side = seg.split("_")[0]
                ua_all[side][k] = body.segment_quat(f"{side}_upper_arm")
        est = {seg: est_all[seg][n_lead[seg]:] for seg in SEGMENTS}
        ua_at_fa = {side: ua_all[side][n_lead[f"{side}_forearm"]:] for side in ("left", "right")}
        # one common earth offset (the sim's north vs the field's), fitted like on the ring data
        cand = [quat.mul(truth[seg].seg_quat, quat.conj(est[seg])) for seg in SEGMENTS]
        q_e = average_quaternion(np.concatenate(cand))
        seg_err = {seg: _rmse_deg(quat.angle_between(quat.mul(q_e, est[seg]),
                                                     truth[seg].seg_quat)) for seg in SEGMENTS}
        elbow = {}
        for side in ("left", "right"):
            fa, ua = f"{side}_forearm", f"{side}_upper_arm"
            t_fa = truth[fa].t_ns
            ua_true = _interp_quat(truth[ua].t_ns, truth[ua].seg_quat, t_fa)
            e = _elbow_flexion(ua_at_fa[side], est[fa]) - _elbow_flexion(ua_true,
                                                                         truth[fa].seg_quat)
            elbow[f"{side}_elbow"] = _rmse_deg(e)
        if not constrain:
            # Per IMU: each node's own sensor orientation against the rig's, after one constant
            # earth offset per node (what a per-IMU filter can be asked for: its heading
            # reference is the local field, which the sim's north need not match).
            per_imu = {}
            for seg in SEGMENTS:
                q_s = sens_all[seg][n_lead[seg]:]
                q_t = truth[seg].sensor_quat
                q_o = average_quaternion(quat.mul(q_t, quat.conj(q_s)))
                per_imu[seg] = _rmse_deg(quat.angle_between(quat.mul(q_o, q_s), q_t))
            out["per_imu_rmse_deg"] = per_imu
            out["mean_per_imu_rmse_deg"] = float(np.mean(list(per_imu.values())))
        out["elbow_constraint" if constrain else "no_constraint"] = {
            "segment_rmse_deg": seg_err,
            "mean_segment_rmse_deg": float(np.mean(list(seg_err.values()))),
            "elbow_angle_rmse_deg": elbow,
            "mean_elbow_angle_rmse_deg": float(np.mean(list(elbow.values())))}
    return out


def _interp_quat(t_src: F64, q: F64, t_dst: F64) -> F64:
    idx = np.clip(np.searchsorted(t_src, t_dst) - 1, 0, len(t_src) - 2)
    a = np.clip((t_dst - t_src[idx]) / np.maximum(t_src[idx + 1] - t_src[idx], 1), 0.0, 1.0)
    return np.asarray(quat.slerp(q[idx], q[idx + 1], a))


def main(words: list[str], argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse eval chain", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path("../shared/data/ring"))
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--sim", default=None, metavar="SCENARIO",
                   help="also measure the elbow constraint on a simulated-rig scenario (TOML)")
    p.add_argument("--sim-lead-in", type=float, default=3.0, metavar="S",
                   help="seconds of static samples before the clip (a session's still start; "
                        "0: start in the clip's motion)")
    p.add_argument("--mag", action="store_true",
                   help="use the magnetometers (off by default: in this recording the five "
                        "magnetometers disagree on north by up to ~150 deg)")
    args = p.parse_args(argv)
    omc_path = args.data / "omc.csv"
    if not omc_path.exists():
        print(f"--data {args.data}: no omc.csv", file=sys.stderr)
        return 2
    try:
        omc, omc_rate = _load(omc_path)
        n_seg = omc.shape[1] // 16
        results: dict[str, Any] = {}
        for kind in ("rigid", "nonrigid"):
            ip = args.data / f"imu_{kind}.csv"
            if not ip.exists():
                continue
            imu, rate = _load(ip)
            t = np.arange(imu.shape[0]) / rate
            q_omc = [resample_quats(omc[:, 16 * s + 12:16 * s + 16], omc_rate, t)
                     for s in range(n_seg)]
            if "structure" not in results:
                cents = [omc[:, 16 * s:16 * s + 12].reshape(-1, 4, 3).mean(1) for s in range(n_seg)]
                order = chain_order(cents)
                joints = []
                for pa, ch in zip(order[:-1], order[1:], strict=True):
                    dof, sv, axis = joint_structure(q_omc[pa], q_omc[ch])
                    joints.append({"parent": pa, "child": ch, "dof": dof,
                                   "singular_values_rad": sv.tolist(), "axis": axis.tolist()})
                results["structure"] = {"order": [f"seg{i + 1}" for i in order],
                                        "joints": joints}
            js = results["structure"]["joints"]
            order = [int(s[3:]) - 1 for s in results["structure"]["order"]]
            results[kind] = evaluate(imu, rate, q_omc, order, js, FilterParams(), args.mag)
    except (OSError, ValueError) as exc:
        print(f"kinefuse eval chain: {exc}", file=sys.stderr)
        return 1
    st = results["structure"]
    print("chain order:", " - ".join(st["order"]))
    for j in st["joints"]:
        print(f"  joint seg{j['parent'] + 1}-seg{j['child'] + 1}: {j['dof']} DOF "
              f"(singular values {np.round(np.degrees(j['singular_values_rad']), 1)} deg)")
    for kind in ("rigid", "nonrigid"):
        if kind not in results:
            continue
        print(f"\nIMUs {kind}: RMSE deg (segments | joint angles of the 1-DOF joints)")
        for label, v in results[kind]["variants"].items():
            segs = " ".join(f"{x:5.2f}" for x in v["segment_rmse_deg"].values())
            angs = " ".join(f"{k} {x:5.2f}" for k, x in v["joint_angle_rmse_deg"].items())
            print(f"  {label:<18} seg mean {v['mean_segment_rmse_deg']:5.2f} [{segs}]  "
                  f"joint mean {v['mean_joint_angle_rmse_deg']:5.2f} ({angs})")
    if args.sim:
        try:
            results["sim"] = evaluate_sim(args.sim, FilterParams(), args.sim_lead_in)
        except (OSError, ValueError) as exc:
            print(f"kinefuse eval chain: --sim {args.sim}: {exc}", file=sys.stderr)
            return 1
        sim = results["sim"]
        print(f"\nsimulated rig {args.sim} ({sim['duration_s']:.0f} s, {args.sim_lead_in:g} s "
              "still before it): RMSE deg")
        per = " ".join(f"{x:5.2f}" for x in sim["per_imu_rmse_deg"].values())
        print(f"  per IMU (sensor, one earth offset per node) mean "
              f"{sim['mean_per_imu_rmse_deg']:5.2f} [{per}]")
        for label in ("no_constraint", "elbow_constraint"):
            v = sim[label]
            segs = " ".join(f"{x:5.2f}" for x in v["segment_rmse_deg"].values())
            el = " ".join(f"{k} {x:5.2f}" for k, x in v["elbow_angle_rmse_deg"].items())
            print(f"  {label:<18} seg mean {v['mean_segment_rmse_deg']:5.2f} [{segs}]  "
                  f"elbow angle {el}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
        print(f"\nwrote {args.json}")
    return 0
