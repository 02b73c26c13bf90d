"""The chaos report of a ``flockctl swarm --faults`` run: figures and must-holds from ground truth.

``chaos_report`` is pure: it takes the run's ground-truth trace (:class:`Trace`, sim_bridge's
side channel), the fault plan, the agents' published lifecycle changes, sim_bridge's setpoint
statistics (``sim_bridge/spstats.py``) and the agents' bus counters, and returns a JSON-ready
dict; ``write_report`` writes it as ``report.json`` and ``report.md``. Definitions
(docs/reliability.md holds the same text):

- **alignment**: the paper's order parameter gamma over the airborne, working vehicles
  (neighbour pairs within r), each truth sample of the flocking window; mean and minimum from
  ``SETTLE_S`` on.
- **minimum separation**: the smallest true 3D distance between two airborne, working vehicles
  over the whole flight (take-off and landing included); **pairs under 0.5 m**: how many
  distinct pairs ever came closer than 0.5 m.
- **time to recover** after a fault: from the fault's end (its clearing event; for a permanent
  fault - a kill never undone, a motor failure - its onset) to the time from which the flock
  stays healthy until the next fault's onset (or the flocking window's end), at least ``HOLD_S``;
  healthy = velocity dispersion (mean speed relative to the group's mean velocity) at most
  ``max(2 x baseline, baseline + 0.1 m/s)`` and alignment at least baseline - 0.05, the
  baselines being the medians over ``[SETTLE_S, first fault)``. 0 if the flock never left
  health; ``None`` when it was not healthy again for ``HOLD_S`` before that next onset.
- **setpoint-stream gaps**: the largest time between two setpoints a vehicle received (sim_bridge
  time), overall and for gaps that began in OFFBOARD, and how many gaps exceeded 0.5 s.
- **bad inputs rejected**: the agents' bus counters (written by each agent process at exit:
  ``records/agent_<i>_bus.jsonl``; a SIGKILLed process writes none) - payloads dropped as invalid
  per kind, payloads refused per reason (auth, replay, bounds, sequence, speed, full, epoch).
- **rejoin**: a restarted agent's time from its restart to its first published FLOCKING.

Must-holds (pass/fail): zero pairs under 0.5 m; no non-finite and no over-bound setpoint
received by sim_bridge; every surviving vehicle (motors working) landed and disarmed; each
restarted agent rejoined within 5 s; a forged command changed nothing (no vehicle that was in
OFFBOARD left it, disarmed or fell, and no agent published another lifecycle than FLOCKING, from
the hostile node's start to ``FORGED_SETTLE_S`` after its end, the bus counters showing the
attack refused).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flockctl.model import flock_metrics
from flockctl.swarm_events import FaultPlan

__all__ = ["Trace", "Episode", "fault_episodes", "chaos_report", "write_report", "read_bus_counters",
           "trace_from_recording", "report_from_run"]

ON_GROUND = 1
SETTLE_S = 10.0  # the flock's first seconds (the stiff start) are not a baseline
HOLD_S = 3.0
REJOIN_LIMIT_S = 5.0
FORGED_SETTLE_S = 2.0
COLLISION_M = 0.5

#: sim_bridge fault keys and their healthy value (a change away from it starts an episode)
_HEALTHY = {"api_loss": 0.0, "api_delay_s": 0.0, "gcs_loss": 0.0, "gcs_delay_s": 0.0,
            "setpoint_loss": 0.0, "setpoint_delay_s": 0.0, "api_cut": False, "gcs_cut": False,
            "link_cut": False, "gps": "ok", "gps_noise_m": None, "battery": None,
            "motor_failure": False, "prearm_fail": ""}
_PERMANENT = {"motor_failure"}


@dataclass
class Trace:
    """Ground truth of a run, one row per truth sample.

    Attributes:
        t_s: (S,) flock time (s since the epoch t0).
        pos_enu_m, vel_enu_m_s: (S, N, 3) true positions and velocities.
        armed, failed: (S, N) bool; landed: (S, N) int (MAV_LANDED_STATE, 1 = on ground).
        modes: S lists of N PX4 mode names.
    """

    t_s: np.ndarray
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    armed: np.ndarray
    landed: np.ndarray
    failed: np.ndarray
    modes: list[list[str]] = field(default_factory=list)

    @property
    def airborne(self) -> np.ndarray:
        return (self.landed != ON_GROUND) & ~self.failed


@dataclass(frozen=True)
class Episode:
    """One fault: what, on whom, from ``onset_s`` to ``clear_s`` (None: never cleared)."""

    label: str
    targets: tuple[int, ...] | None
    onset_s: float
    clear_s: float | None

    @property
    def end_s(self) -> float:
        return self.onset_s if self.clear_s is None else self.clear_s


def fault_episodes(plan: FaultPlan) -> list[Episode]:
    """The plan's faults as episodes (onset, clearing). Tracked per fault key and target (a
    vehicle cleared alone ends its own episode; a new value of an open key - GPS degraded, then
    lost - ends the old episode and starts a new one), then merged: the targets of episodes with
    the same fault, onset and clearing form one episode."""
    open_: dict[tuple[str, Any], tuple[str, float]] = {}  # (key, target) -> (label, onset)
    raw: list[tuple[str, Any, float, float | None]] = []

    def start(key: str, who: Any, t: float, label: str | None = None) -> None:
        label = label or key
        held = open_.get((key, who))
        if held is not None and held[0] == label:
            return
        if held is not None:
            stop(key, who, t)
        open_[(key, who)] = (label, t)

    def stop(key: str, who: Any, t: float) -> None:
        held = open_.pop((key, who), None)
        if held is not None:
            raw.append((held[0], who, held[1], t))

    timeline = sorted([(e.t_flock_s, 0, e) for e in plan.vehicle_events]
                      + [(e.t_flock_s, 1, e) for e in plan.agent_events]
                      + [(e.t_flock_s, 2, e) for e in plan.hostile], key=lambda x: x[:2])
    for t, kind, ev in timeline:
        if kind == 0:
            whos = ev.vehicles if ev.vehicles is not None else (None,)
            for key, value in ev.changes.items():
                label = f"{key}={value}" if isinstance(value, str) else key
                for who in whos:
                    if value == _HEALTHY.get(key):
                        stop(key, who, t)
                    elif key in _PERMANENT:
                        raw.append((key, who, t, None))
                    else:
                        start(key, who, t, label)
        elif kind == 1:
            a = ev.action
            whos = ev.agents if ev.agents is not None else (None,)
            if a in ("kill", "mute"):
                for who in whos:
                    start(a, who, t)
            elif a in ("restart", "join", "unmute"):
                base = "mute" if a == "unmute" else "kill"
                for who in whos:
                    if (base, who) in open_:
                        stop(base, who, t)
                    elif a == "restart":
                        raw.append(("restart", who, t, t))
            elif a == "zenoh":
                for key, v in (("zenoh_loss", ev.zenoh_loss), ("zenoh_delay_s", ev.zenoh_delay_s)):
                    if v is None:
                        continue
                    for who in whos:
                        (start if v > 0 else stop)(key, who, t)
            elif a == "partition":
                start("partition", None, t)
            elif a == "heal":
                stop("partition", None, t)
            elif a == "land":
                for who in whos:
                    raw.append(("land", who, t, t))
        else:
            raw.append(("hostile", None, t, t + ev.duration_s))
    raw += [(label, who, t, None) for (_key, who), (label, t) in open_.items()]
    merged: dict[tuple[str, float, float | None], set] = {}
    for label, who, t0, t1 in raw:
        merged.setdefault((label, t0, t1), set()).add(who)
    out = [Episode(label, None if None in whos else tuple(sorted(whos)), t0, t1)
           for (label, t0, t1), whos in merged.items()]
    return sorted(out, key=lambda e: (e.onset_s, e.label, math.inf if e.clear_s is None else e.clear_s,
                                      e.targets or ()))


def _series(trace: Trace, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(S,) alignment gamma and velocity dispersion over the airborne, working vehicles."""
    S = len(trace.t_s)
    gamma, disp = np.full(S, np.nan), np.full(S, np.nan)
    air = trace.airborne
    for s in range(S):
        a = air[s]
        if a.sum() < 2:
            continue
        fm = flock_metrics(trace.pos_enu_m[s][a, :2], trace.vel_enu_m_s[s][a, :2], radius_m)
        gamma[s], disp[s] = fm.gamma, fm.velocity_dispersion
    return gamma, disp


def _separation(trace: Trace) -> tuple[float, list[list[int]]]:
    """Smallest 3D distance between airborne working vehicles, the pairs ever under 0.5 m."""
    best, pairs = math.inf, set()
    air = trace.airborne
    for s in range(len(trace.t_s)):
        idx = np.flatnonzero(air[s])
        if idx.size < 2:
            continue
        p = trace.pos_enu_m[s][idx]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        iu = np.triu_indices(idx.size, 1)
        best = min(best, float(d[iu].min()))
        for k in np.flatnonzero(d[iu] < COLLISION_M):
            pairs.add((int(idx[iu[0][k]]), int(idx[iu[1][k]])))
    return best, [list(p) for p in sorted(pairs)]


def _recovery(t: np.ndarray, healthy: np.ndarray, t_from: float, t_stop: float) -> float | None:
    """Seconds from ``t_from`` until the flock is healthy for good: healthy at every sample from
    then to ``t_stop`` (the next fault's onset or the window's end), for at least HOLD_S. 0 if
    never unhealthy in ``[t_from, t_stop)``; None if the last healthy stretch is too short."""
    sel = np.flatnonzero((t >= t_from) & (t < t_stop))
    if sel.size == 0:
        return None
    bad = sel[~healthy[sel]]
    if bad.size == 0:
        return 0.0
    after = sel[sel > bad[-1]]
    if after.size == 0:
        return None
    back = float(t[after[0]])
    if t_stop - back < HOLD_S or float(t[after[-1]]) - back < HOLD_S - 0.5:
        return None
    return back - t_from


def read_bus_counters(records_dir: Path) -> dict[int, list[dict]]:
    """The agents' exit rows ``agent_<i>_bus.jsonl`` (one per process), by agent id."""
    out: dict[int, list[dict]] = {}
    for p in sorted(Path(records_dir).glob("agent_*_bus.jsonl")):
        for line in p.read_text().splitlines():
            try:
                row = json.loads(line)
                out.setdefault(int(row["agent"]), []).append(row)
            except (ValueError, KeyError, TypeError):
                continue
    return out


def _sum_counts(rows: list[dict], field_: str) -> dict[str, int]:
    tot: dict[str, int] = {}
    for r in rows:
        for k, v in (r.get(field_) or {}).items():
            tot[k] = tot.get(k, 0) + int(v)
    return tot


def chaos_report(
    trace: Trace,
    plan: FaultPlan,
    *,
    duration_s: float,
    radius_m: float,
    lifecycle_log: list[tuple[float, int, str]] = (),  # type: ignore[assignment]
    setpoint_stats: list[dict] | None = None,
    bus_counters: dict[int, list[dict]] | None = None,
    hostile_sent: list[dict[str, int]] = (),  # type: ignore[assignment]
    restarts: list[tuple[float, int]] = (),  # type: ignore[assignment]
    flock_ids: tuple[int, ...] | None = None,
    extra: dict | None = None,
) -> dict[str, Any]:
    """The report (see the module docstring). ``restarts``: (flock time, agent) of each agent
    (re)start by a fault event; ``flock_ids``: the vehicles that flew (default all)."""
    t = np.asarray(trace.t_s, dtype=float)
    n = trace.pos_enu_m.shape[1] if trace.pos_enu_m.ndim == 3 else 0
    gamma, disp = _series(trace, radius_m)
    window = (t >= SETTLE_S) & (t <= duration_s)
    episodes = fault_episodes(plan)
    first_fault = min((e.onset_s for e in episodes), default=duration_s)
    base_sel = (t >= SETTLE_S) & (t < first_fault) & np.isfinite(disp)
    if base_sel.sum() >= 5:
        base_disp = float(np.median(disp[base_sel]))
        base_gamma = float(np.nanmedian(gamma[base_sel])) if np.isfinite(gamma[base_sel]).any() else math.nan
    else:  # no quiet time before the first fault: the whole window's best tenth
        ok = window & np.isfinite(disp)
        base_disp = float(np.quantile(disp[ok], 0.1)) if ok.any() else math.nan
        okg = window & np.isfinite(gamma)
        base_gamma = float(np.quantile(gamma[okg], 0.9)) if okg.any() else math.nan
    disp_tol = max(2.0 * base_disp, base_disp + 0.1) if math.isfinite(base_disp) else math.inf
    with np.errstate(invalid="ignore"):
        healthy = np.isfinite(disp) & (disp <= disp_tol)
        if math.isfinite(base_gamma):
            healthy &= ~(gamma < base_gamma - 0.05)  # NaN gamma (no pairs in r) does not count against

    def fnum(x: float | None, nd: int = 3) -> float | None:
        return None if x is None or not math.isfinite(x) else round(float(x), nd)

    faults = []
    onsets = sorted({e.onset_s for e in episodes})
    for e in episodes:
        during = (t >= e.onset_s) & (t <= e.end_s + HOLD_S)
        t_stop = next((o for o in onsets if o > e.end_s), duration_s)
        rec = _recovery(t, healthy, e.end_s, min(t_stop, duration_s))
        faults.append({
            "fault": e.label, "targets": "all" if e.targets is None else list(e.targets),
            "onset_s": fnum(e.onset_s, 2), "clear_s": fnum(e.clear_s, 2),
            "recover_s": fnum(rec, 2),
            "worst_dispersion_m_s": fnum(float(np.nanmax(disp[during])) if np.isfinite(disp[during]).any() else None),
            "min_alignment": fnum(float(np.nanmin(gamma[during])) if np.isfinite(gamma[during]).any() else None),
        })
    min_sep, close_pairs = _separation(trace)

    # setpoints as sim_bridge received them
    sp = setpoint_stats or []
    sp_ids = set(flock_ids) if flock_ids is not None else None
    sp_fly = [r for r in sp if sp_ids is None or r.get("id") in sp_ids]
    nonfinite = sum(int(r.get("nonfinite", 0)) for r in sp)
    over = sum(int(r.get("over_bound", 0)) for r in sp)
    gaps = {str(r["id"]): {"max_gap_s": r.get("max_gap_s"), "max_gap_offboard_s": r.get("max_gap_offboard_s"),
                           "gaps_over_0_5_s": r.get("gaps_over_0_5_s"), "received": r.get("received")}
            for r in sp_fly}

    # landing
    last = len(t) - 1
    if last >= 0:
        survivors = [i for i in range(n) if not trace.failed[last, i]]
        landed = [i for i in survivors if not trace.armed[last, i] and trace.landed[last, i] == ON_GROUND]
        failed = [i for i in range(n) if trace.failed[last, i]]
    else:
        survivors, landed, failed = [], [], []

    # rejoin of restarted agents
    rejoins = []
    for t_r, a in restarts:
        t_f = next((tt for tt, ag, lc in lifecycle_log if ag == a and lc == "FLOCKING" and tt > t_r), None)
        rejoins.append({"agent": a, "restart_s": fnum(t_r, 2),
                        "flocking_s": fnum(t_f, 2), "rejoin_s": fnum(None if t_f is None else t_f - t_r, 2)})

    # bad inputs
    bus = bus_counters or {}
    rows = [r for rs in bus.values() for r in rs]
    invalid = _sum_counts(rows, "invalid")
    rejected = _sum_counts(rows, "rejected")
    per_agent = {str(a): {"invalid": _sum_counts(rs, "invalid"), "rejected": _sum_counts(rs, "rejected"),
                          "processes": len(rs)} for a, rs in sorted(bus.items())}

    # forged commands: nothing changed
    forged = []
    hostile = list(plan.hostile)
    for h in hostile:
        t0, t1 = h.t_flock_s, h.t_flock_s + h.duration_s + FORGED_SETTLE_S
        k0 = int(np.searchsorted(t, t0))
        sel = np.flatnonzero((t >= t0) & (t <= min(t1, duration_s)))
        changed = []
        if k0 < len(t) and trace.modes:
            was = [i for i in range(n) if trace.modes[k0][i] == "OFFBOARD" and trace.armed[k0, i]]
            for i in was:
                bad = [k for k in sel if trace.modes[k][i] != "OFFBOARD" or not trace.armed[k, i]
                       or trace.failed[k, i]]
                if bad:
                    changed.append({"vehicle": i, "at_s": fnum(t[bad[0]], 2), "mode": trace.modes[bad[0]][i]})
        lc_changed = [{"agent": ag, "at_s": fnum(tt, 2), "lifecycle": lc} for tt, ag, lc in lifecycle_log
                      if t0 <= tt <= min(t1, duration_s) and lc != "FLOCKING"]
        forged.append({"window_s": [fnum(t0, 2), fnum(min(t1, duration_s), 2)], "attacks": list(h.attacks),
                       "vehicles_changed": changed, "lifecycles_changed": lc_changed,
                       "ok": not changed and not lc_changed})
    refused = sum(rejected.values()) + sum(invalid.values())

    def verdict(ok: bool | None) -> str:
        return "n/a" if ok is None else ("PASS" if ok else "FAIL")

    must = {
        "zero pairs under 0.5 m": verdict(not close_pairs),
        "no non-finite or over-bound setpoint received": verdict(
            None if not sp else (nonfinite == 0 and over == 0)),
        "every surviving vehicle landed": verdict(None if last < 0 else len(landed) == len(survivors)),
        "a restarted agent rejoins within 5 s": verdict(None if not rejoins else all(
            r["rejoin_s"] is not None and r["rejoin_s"] <= REJOIN_LIMIT_S for r in rejoins)),
        "a forged command changes nothing": verdict(None if not forged else (
            all(f["ok"] for f in forged) and refused > 0)),
    }
    in_win = window & np.isfinite(gamma)
    in_win_d = window & np.isfinite(disp)
    return {
        "definitions": "docs/reliability.md",
        "duration_s": duration_s,
        "alignment": {"mean": fnum(float(gamma[in_win].mean()) if in_win.any() else None),
                      "min": fnum(float(gamma[in_win].min()) if in_win.any() else None),
                      "baseline": fnum(base_gamma)},
        "velocity_dispersion_m_s": {"mean": fnum(float(disp[in_win_d].mean()) if in_win_d.any() else None),
                                    "max": fnum(float(disp[in_win_d].max()) if in_win_d.any() else None),
                                    "baseline": fnum(base_disp), "healthy_at_most": fnum(disp_tol)},
        "min_separation_m": fnum(min_sep),
        "pairs_under_0_5_m": len(close_pairs),
        "close_pairs": close_pairs,
        "faults": faults,
        "setpoints": {"nonfinite": nonfinite, "over_bound": over,
                      "max_gap_s": max((g["max_gap_s"] or 0.0 for g in gaps.values()), default=None),
                      "max_gap_offboard_s": max((g["max_gap_offboard_s"] or 0.0 for g in gaps.values()),
                                                default=None),
                      "max_h_m_s": max((float(r.get("max_h_m_s", 0.0)) for r in sp), default=None),
                      "per_vehicle": gaps},
        "bad_inputs": {"invalid": invalid, "rejected": rejected, "total": refused, "per_agent": per_agent,
                       "agents_reporting": len(bus)},
        "hostile_sent": list(hostile_sent),
        "landing": {"survivors": survivors, "landed": landed, "motor_failed": failed},
        "rejoins": rejoins,
        "forged": forged,
        "must_hold": must,
        "ok": all(v != "FAIL" for v in must.values()),
        **({"run": extra} if extra else {}),
    }


def report_markdown(rep: dict[str, Any], title: str = "chaos report") -> str:
    """A short human form of :func:`chaos_report`'s dict."""
    a, d, sp, bad = rep["alignment"], rep["velocity_dispersion_m_s"], rep["setpoints"], rep["bad_inputs"]
    lines = [f"# {title}", "",
             f"- alignment (gamma, {SETTLE_S:g} s on): mean {a['mean']}, min {a['min']}",
             f"- velocity dispersion: mean {d['mean']} m/s, max {d['max']} m/s "
             f"(healthy at most {d['healthy_at_most']})",
             f"- minimum separation (3D, whole flight): {rep['min_separation_m']} m; "
             f"pairs under 0.5 m: {rep['pairs_under_0_5_m']}",
             f"- setpoints received by sim_bridge: {sp['nonfinite']} non-finite, {sp['over_bound']} over "
             f"bound (max horizontal {sp['max_h_m_s']} m/s); largest gap {sp['max_gap_s']} s "
             f"({sp['max_gap_offboard_s']} s begun in OFFBOARD)",
             f"- bad inputs refused by the agents' buses: {bad['total']} "
             f"(invalid {bad['invalid']}, rejected {bad['rejected']}; {bad['agents_reporting']} agents reporting)",
             f"- landed: {len(rep['landing']['landed'])}/{len(rep['landing']['survivors'])} survivors "
             f"(motor failed: {rep['landing']['motor_failed']})"]
    for r in rep["rejoins"]:
        lines.append(f"- agent {r['agent']} restarted at {r['restart_s']} s: FLOCKING at {r['flocking_s']} s "
                     f"(rejoin {r['rejoin_s']} s)")
    if rep["faults"]:
        lines += ["", "| fault | targets | onset s | clear s | recover s | worst dispersion m/s | min alignment |",
                  "|---|---|---|---|---|---|---|"]
        for f in rep["faults"]:
            lines.append(f"| {f['fault']} | {f['targets']} | {f['onset_s']} | {f['clear_s']} | "
                         f"{'not recovered' if f['recover_s'] is None else f['recover_s']} | "
                         f"{f['worst_dispersion_m_s']} | {f['min_alignment']} |")
    lines += ["", "Must hold:", ""]
    lines += [f"- {v}: {k}" for k, v in rep["must_hold"].items()]
    lines += ["", f"Result: {'OK' if rep['ok'] else 'NOT OK'}", ""]
    return "\n".join(lines)


def write_report(out_dir: Path, rep: dict[str, Any], title: str = "chaos report") -> None:
    out = Path(out_dir)
    (out / "report.json").write_text(json.dumps(rep, indent=2, default=_json) + "\n")
    (out / "report.md").write_text(report_markdown(rep, title))


def trace_from_recording(path: Path, t0_unix_s: float | None = None) -> Trace:
    """The ground truth of a ``flockctl swarm`` recording (``recording.mcap``) as a Trace, in
    flock time about ``t0_unix_s`` (default: the recording's epoch - which, with a hostile node
    on the bus, may be a forged one: the recorder keeps every payload, signed or not)."""
    from flockctl.gcs.replay import Recording

    rec = Recording(Path(path))
    if t0_unix_s is None and rec.epoch is not None:
        t0_unix_s = rec.epoch.t0_unix_s
    if not rec.truth or t0_unix_s is None:
        raise ValueError(f"{path}: no ground truth or no epoch in the recording")
    vs = rec.truth
    return Trace(np.asarray(rec.truth_t) - t0_unix_s,
                 np.array([[v["pos_enu_m"] for v in s] for s in vs], dtype=float),
                 np.array([[v["vel_enu_m_s"] for v in s] for s in vs], dtype=float),
                 np.array([[bool(v["armed"]) for v in s] for s in vs]),
                 np.array([[int(v["landed_state"]) for v in s] for s in vs]),
                 np.array([[bool(v.get("motor_failed", False)) for v in s] for s in vs]),
                 [[str(v["mode"]) for v in s] for s in vs])


def report_from_run(out_dir: Path) -> dict[str, Any]:
    """Recompute a run's report from its out dir: the recording's ground truth and the inputs
    the runner saved (``chaos_inputs.json``), e.g. after a change of a definition."""
    from flockctl.swarm_events import load_fault_plan

    out = Path(out_dir)
    inp = json.loads((out / "chaos_inputs.json").read_text())
    plan = load_fault_plan(inp["faults"], inp["vehicles"])
    return chaos_report(
        trace_from_recording(out / "recording.mcap", inp.get("t0_unix_s")), plan, duration_s=inp["duration_s"],
        radius_m=inp["radius_m"], lifecycle_log=[tuple(x) for x in inp["lifecycle_log"]],
        setpoint_stats=inp["setpoint_stats"], bus_counters=read_bus_counters(out / "records"),
        hostile_sent=inp["hostile_sent"], restarts=[tuple(x) for x in inp["restarts"]],
        flock_ids=tuple(inp["flock_ids"]), extra=inp.get("extra"))


def _json(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
