"""Timing figures of concurrent inference and adaptation (the paper's timing table).

Per participant (:func:`participant_stats`): inference latency mean / p50 / p99 / max over the
measured steps (after the warm-up; the estimator's ``step`` call: one raw sample in, one estimate
out), the sample-to-estimate time (the step's start lateness behind its 10 ms tick, from OS wake-up
or idle-time work that overran, plus its latency), deadline misses (sample-to-estimate >
:data:`gaittools.conventions.DEADLINE_MS`), the idle-time work between steps (``prepare`` and warm
passes, see :class:`gaittools.runtime.replay.RealtimeReplay`) and how busy the inference core was
(awake time per 10 ms period, idle-time work included),
the adaptation time of every triggered update (measured on the worker, from receiving the cycle to
publishing its result), skipped updates (rejected: non-finite; superseded: a later update was due at
the same cycle start, so this one was never served alone), late updates (not back by the start of
cycle t + 2), the backlog (cycles already waiting at the worker when a new one was handed over: the
maximum, and how many cycles queued) and the fault counters.

Across participants (:func:`summarize`), as the paper: inference mean and p99 summarized over
participants as mean ± SD (ddof 1), the pooled miss rate, adaptation pooled over updates (mean ± SD,
p99, maximum). :func:`timing_table` renders the markdown table.

These figures depend on the machine and on what else runs on it: they are written under
``metrics/timing/`` (git-ignored, no DVC out), never into the committed metrics.
"""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gaittools.conventions import DEADLINE_MS, SAMPLE_PERIOD_S


def _f(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _pct(x: np.ndarray, q: float) -> float | None:
    return _f(np.percentile(x, q)) if x.size else None


def participant_stats(replay: Any) -> dict[str, Any]:
    """The figures of one :class:`~gaittools.runtime.replay.RealtimeReplay` (JSON-ready)."""
    lat = np.asarray(replay.latency_ms_, dtype=np.float64)
    u = replay.updates_
    adapt = u["adapt_ms"].to_numpy(dtype=np.float64) if len(u) else np.zeros(0)
    adapt = adapt[np.isfinite(adapt)]
    est = replay.estimator_
    triggered = len(u)
    rejected = int(u["rejected"].sum()) if len(u) else 0
    superseded = int(u["superseded"].sum()) if len(u) else 0
    applied = int(u["applied_at"].notna().sum()) if len(u) else 0
    late = int(u["received_late"].sum()) if len(u) else 0
    applied_late = int(u["applied_late"].sum()) if len(u) else 0
    err = replay.worker_error_
    late_start = np.maximum(np.asarray(replay.tick_late_ms_, dtype=np.float64), 0.0)
    s2e = late_start + lat
    idle = np.asarray(getattr(replay, "idle_ms_", np.zeros(0)), dtype=np.float64)
    busy = np.asarray(getattr(replay, "busy_ms_", np.zeros(0)), dtype=np.float64)
    warm = np.asarray(getattr(replay, "warm_passes_", np.zeros(0)), dtype=np.float64)
    period_ms = 1e3 * SAMPLE_PERIOD_S
    steal = np.asarray(getattr(replay, "steal_ticks_", np.zeros(lat.size)), dtype=np.int64)
    rq = np.asarray(getattr(replay, "runqueue_ns_", np.zeros(lat.size)), dtype=np.int64)
    mf = np.asarray(getattr(replay, "major_faults_", np.zeros(lat.size)), dtype=np.int64)
    cpu = np.asarray(getattr(replay, "on_cpu_ns_", np.zeros(lat.size)), dtype=np.int64)
    locked, lock_reason = getattr(replay, "memory_locked_", (False, "unknown"))
    probed = bool(getattr(replay, "probe_available_", False)) and steal.size == lat.size
    tick_ms = float(getattr(replay, "steal_tick_ms_", 10.0))
    other_ms, witness = _other_core_stalls(replay, s2e)
    return {
        "steps": int(lat.size),
        "inference_ms": {"mean": _f(lat.mean()) if lat.size else None, "p50": _pct(lat, 50), "p99": _pct(lat, 99),
                         "max": _f(lat.max()) if lat.size else None},
        "sample_to_estimate_ms": {"mean": _f(s2e.mean()) if s2e.size else None, "p99": _pct(s2e, 99),
                                  "max": _f(s2e.max()) if s2e.size else None},
        "misses": int((s2e > DEADLINE_MS).sum()),
        "miss_causes": miss_causes(s2e, steal, rq, mf, available=probed, machine=other_ms > 0),
        "memory_locked": bool(locked), "memory_lock_note": lock_reason,
        "miss_details": miss_details(s2e, late_start, lat, np.stack([steal, rq, mf, cpu], axis=1),
                                     other_core_ms=other_ms) if probed else [],
        "witness": witness,
        "stalls": {"probed": probed,
                   "major_faults": int(mf[-1] - mf[0]) if probed and mf.size else None,
                   "host_steal_ms": _f(tick_ms * (steal[-1] - steal[0])) if probed and steal.size else None,
                   "runqueue_wait_ms": _f(1e-6 * (rq[-1] - rq[0])) if probed and rq.size else None},
        "tick_late_ms_p99": _pct(np.asarray(replay.tick_late_ms_), 99),
        "idle": {"policy": getattr(replay, "idle", None), "lead_ms": 1e3 * float(getattr(replay, "idle_lead_s", 0.0)),
                 "work_ms_mean": _f(idle.mean()) if idle.size else None, "work_ms_p99": _pct(idle, 99),
                 "warm_passes_mean": _f(warm.mean()) if warm.size else None},
        "busy_pct": {"mean": _f(100.0 * busy.mean() / period_ms) if busy.size else None,
                     "p99": _f(100.0 * np.percentile(busy, 99) / period_ms) if busy.size else None},
        "cycles": len(replay.cycles_),
        "updates": {"triggered": triggered, "applied": applied, "rejected": rejected, "superseded": superseded,
                    "skipped": rejected + superseded, "late": late, "applied_late": applied_late,
                    "not_applied_at_end": triggered - applied - rejected - superseded},
        "adaptation_ms": [float(x) for x in adapt],
        "queue_wait_ms_max": _f(u["queue_wait_ms"].max()) if len(u) else None,
        "swaps": len(est.swaps_),
        "backlog_max": int(replay.backlog_max_),
        "queued_cycles": int(replay.queued_cycles_),
        "dropped_cycles": int(replay.dropped_cycles_),
        "worker_died_at_cycle": replay.worker_died_at_,
        "worker_error": None if err is None else str(err).splitlines()[0],
        "samples": {"held": int(est.n_held_), "pitch_fallback": int(est.n_pitch_fallback_),
                    "invalid": int(est.n_invalid_)},
    }


def _other_core_stalls(replay: Any, s2e: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """Per step, the longest stall of the witness's core (:mod:`gaittools.runtime.witness`) that
    overlaps a deadline miss's interval (from the thread's wake-up before its tick to its estimate),
    in ms (0: none, and for every step that met its deadline); and the witness's summary."""
    from gaittools.runtime.witness import overlapping_stall_ms

    out = np.zeros(s2e.size)
    rep = getattr(replay, "witness_", None)
    tick0 = getattr(replay, "tick0_", None)
    if rep is None or tick0 is None:
        return out, {"available": False, "note": getattr(replay, "witness_note_", None) or "no witness"}
    missed = np.flatnonzero(s2e > DEADLINE_MS)
    tick = tick0 + missed * SAMPLE_PERIOD_S
    lead = float(getattr(replay, "idle_lead_s", 0.0)) if getattr(replay, "idle", "sleep") != "sleep" else 0.0
    out[missed] = overlapping_stall_ms(tick - lead, tick + 1e-3 * s2e[missed], rep.stalls())
    return out, {"available": True, **rep.summary()}


class StallProbe:
    """Per-tick counters that say why a step started late (Linux; elsewhere :attr:`available` is
    False and :meth:`read` returns zeros).

    - **page faults**: the calling thread's major faults (``getrusage(RUSAGE_THREAD)``): a page the
      kernel had evicted read back from disk inside the loop (``timing.lock_memory`` prevents it);
    - **run-queue wait**: the calling thread's time runnable but not running
      (``/proc/thread-self/schedstat``, ns): another task of this system had the core (a SCHED_FIFO
      priority, ``timing.rt_priority``, removes that), or the host took the virtual CPU while the
      thread was queued (the kernel's run-queue clock includes steal);
    - **host steal**: the inference core's steal time in ``/proc/stat`` (time the hypervisor ran
      something else on this virtual CPU; the guest cannot prevent it), in clock ticks
      (``SC_CLK_TCK``, usually 10 ms): coarse, a steal shorter than a tick may not show.

    The thread's on-CPU time (schedstat, ns) is read too: a stall with none of the above and little
    on-CPU time was spent blocked in this process (the GIL, I/O); one with on-CPU time close to its
    length was spent "running" as far as this system knows (kernel work in the thread's context, or
    the host stopping the virtual CPU without reporting steal). :func:`miss_details` lists them.

    Open it on the inference thread; :meth:`read` is two ``pread`` calls and a ``getrusage`` (a few
    µs), done after each step's hand-over work, off the step's latency."""

    def __init__(self, core: int | None) -> None:
        self.core = core
        self.tick_ms = 1e3 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 10.0
        self._key = (b"cpu " if core is None else b"cpu%d " % int(core))
        self._fds: list[int] = []
        self.available = False
        try:
            import resource

            self._getrusage, self._who = resource.getrusage, resource.RUSAGE_THREAD
        except (ImportError, AttributeError):  # not Linux
            return
        try:
            self._stat = os.open("/proc/stat", os.O_RDONLY)
            self._fds.append(self._stat)
            self._sched = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
            self._fds.append(self._sched)
            self.available = True
            self.read()
        except (OSError, ValueError, IndexError):  # no /proc, no schedstat, an unexpected format
            self.close()

    def read(self) -> tuple[int, int, int, int]:
        """(steal ticks of the core, run-queue wait ns of this thread, its major faults, its on-CPU
        ns) so far."""
        if not self.available:
            return 0, 0, 0, 0
        st = os.pread(self._stat, 65536, 0)
        i = st.find(self._key)
        if i < 0:
            raise ValueError(f"/proc/stat has no {self._key!r} line")
        steal = int(st[i:st.find(b"\n", i)].split()[8])
        on_cpu, rq = os.pread(self._sched, 256, 0).split()[:2]
        return steal, int(rq), int(self._getrusage(self._who).ru_majflt), int(on_cpu)

    def close(self) -> None:
        """Close the files (idempotent); :meth:`read` returns zeros afterwards."""
        for fd in self._fds:
            os.close(fd)
        self._fds = []
        self.available = False


MISS_CAUSES: tuple[str, ...] = ("machine_stall", "page_fault", "runqueue_wait", "host_steal", "unattributed")
"""What :func:`miss_causes` attributes a deadline miss to (in this order of precedence)."""


def miss_causes(s2e_ms: np.ndarray, steal: np.ndarray, rq_ns: np.ndarray, majflt: np.ndarray | None = None, *,
                available: bool = True, rq_ms: float = 1.0, machine: np.ndarray | None = None) -> dict[str, int]:
    """Attribute each deadline miss (``s2e_ms > DEADLINE_MS``) from the :class:`StallProbe` counters
    read after every step: step ``i``'s interval runs from the reading after step ``i - 1`` to the one
    after step ``i``. ``machine_stall``: ``machine[i]`` (the stall witness on the other core was
    stopped too during the miss, :mod:`gaittools.runtime.witness`: the whole machine stalled, and the
    counters below are its symptoms); else ``page_fault``: the thread took a major fault in it; else
    ``runqueue_wait``: it waited ≥ ``rq_ms`` on the run queue; else ``host_steal``: the core's steal
    counter advanced. A miss with none of these right after a miss is the same stall's catch-up (the
    samples that arrived during it are stepped back to back, each past its deadline) and takes that
    miss's cause; otherwise ``unattributed`` (also without a probe)."""
    out = dict.fromkeys(MISS_CAUSES, 0)
    majflt = np.zeros_like(np.asarray(steal)) if majflt is None else majflt
    missed = np.asarray(s2e_ms) > DEADLINE_MS
    prev = None  # the cause of step i - 1 when it missed
    for i in range(missed.size):
        if not missed[i]:
            prev = None
            continue
        cause = "unattributed"
        if machine is not None and machine[i]:
            cause = "machine_stall"
        elif available and i > 0:
            if majflt[i] > majflt[i - 1]:
                cause = "page_fault"
            elif (rq_ns[i] - rq_ns[i - 1]) >= rq_ms * 1e6:
                cause = "runqueue_wait"
            elif steal[i] > steal[i - 1]:
                cause = "host_steal"
            elif prev is not None:
                cause = prev
        out[cause] += 1
        prev = cause
    return out


def miss_details(s2e_ms: np.ndarray, tick_late_ms: np.ndarray, lat_ms: np.ndarray, counters: np.ndarray, *,
                 other_core_ms: np.ndarray | None = None, limit: int = 20) -> list[dict[str, Any]]:
    """The first ``limit`` deadline misses with what the :class:`StallProbe` saw in their interval:
    ``counters`` is (n, 4): steal ticks, run-queue ns, major faults, on-CPU ns after each step;
    ``other_core_ms`` the witness's longest overlapping stall per step (0: none)."""
    out = []
    for i in np.flatnonzero(np.asarray(s2e_ms) > DEADLINE_MS)[:limit]:
        d = counters[i] - counters[i - 1] if i > 0 else np.zeros(4, dtype=np.int64)
        out.append({"row": int(i), "sample_to_estimate_ms": _f(s2e_ms[i]), "tick_late_ms": _f(tick_late_ms[i]),
                    "step_ms": _f(lat_ms[i]), "steal_ticks": int(d[0]), "runqueue_ms": _f(1e-6 * d[1]),
                    "major_faults": int(d[2]), "on_cpu_ms": _f(1e-6 * d[3]),
                    "other_core_stall_ms": None if other_core_ms is None else _f(other_core_ms[i])})
    return out


def _mean_sd(values: Sequence[float]) -> dict[str, float | None]:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if v.size == 0:
        return {"mean": None, "sd": None}
    return {"mean": _f(v.mean()), "sd": _f(v.std(ddof=1)) if v.size > 1 else None}


def summarize(per_participant: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The paper's summary of one (architecture, backend) over participants."""
    ps = list(per_participant.values())
    steps = sum(p["steps"] for p in ps)
    misses = sum(p["misses"] for p in ps)
    adapt = np.asarray([x for p in ps for x in p["adaptation_ms"]], dtype=np.float64)
    up = {k: sum(p["updates"][k] for p in ps) for k in ("triggered", "applied", "rejected", "superseded",
                                                        "skipped", "late", "applied_late", "not_applied_at_end")}
    return {
        "participants": len(ps),
        "inference_mean_ms": _mean_sd([p["inference_ms"]["mean"] for p in ps]),
        "inference_p99_ms": _mean_sd([p["inference_ms"]["p99"] for p in ps]),
        "inference_max_ms": _f(max((p["inference_ms"]["max"] or 0.0) for p in ps)) if ps else None,
        "sample_to_estimate_p99_ms": _mean_sd([p.get("sample_to_estimate_ms", {}).get("p99") for p in ps]),
        "idle_work_ms": _mean_sd([p.get("idle", {}).get("work_ms_mean") for p in ps]),
        "busy_pct": _mean_sd([p.get("busy_pct", {}).get("mean") for p in ps]),
        "steps": int(steps),
        "misses": int(misses),
        "miss_causes": {k: int(sum(p.get("miss_causes", {}).get(k, 0) for p in ps)) for k in MISS_CAUSES},
        "major_faults": int(sum(p.get("stalls", {}).get("major_faults") or 0 for p in ps)),
        "memory_locked": all(p.get("memory_locked", False) for p in ps),
        "host_steal_ms": _f(sum(p.get("stalls", {}).get("host_steal_ms") or 0.0 for p in ps)),
        "runqueue_wait_ms": _f(sum(p.get("stalls", {}).get("runqueue_wait_ms") or 0.0 for p in ps)),
        "miss_pct": _f(100.0 * misses / steps) if steps else None,
        "witness": _witness_summary(ps),
        "adaptation_ms": {"n": int(adapt.size), "mean": _f(adapt.mean()) if adapt.size else None,
                          "sd": _f(adapt.std(ddof=1)) if adapt.size > 1 else None,
                          "p99": _pct(adapt, 99), "max": _f(adapt.max()) if adapt.size else None},
        "updates": up,
        "queue_wait_ms_max": _f(max((p.get("queue_wait_ms_max") or 0.0) for p in ps)) if ps else None,
        "backlog_max": int(max((p["backlog_max"] for p in ps), default=0)),
        "queued_cycles": int(sum(p["queued_cycles"] for p in ps)),
        "worker_deaths": int(sum(p["worker_died_at_cycle"] is not None for p in ps)),
        "held_samples": int(sum(p["samples"]["held"] for p in ps)),
    }


def _witness_summary(ps: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    ws = [p["witness"] for p in ps if p.get("witness", {}).get("available")]
    if not ws:
        return {"participants": 0}
    return {"participants": len(ws), "fifo": all(w["fifo"] for w in ws),
            "stalls": int(sum(w["stalls"] for w in ws)), "stall_min_ms": ws[0]["stall_min_ms"],
            "stalls_ge_10ms": int(sum(w["stalls_ge_10ms"] for w in ws)),
            "max_ms": _f(max(w["max_ms"] for w in ws)), "seconds": _f(sum(w["seconds"] for w in ws))}


def machine() -> dict[str, Any]:
    """What the figures were measured on (no host name)."""
    import torch

    return {"cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def _pm(d: Mapping[str, Any], fmt: str = ".2f") -> str:
    if d.get("mean") is None:
        return "–"
    return format(d["mean"], fmt) + ("" if d.get("sd") is None else " ± " + format(d["sd"], fmt))


def _v(x: Any, fmt: str = ".1f") -> str:
    return "–" if x is None else format(x, fmt)


ARCH_NAMES = {"lstm": "LSTM", "tcn": "TCN", "transformer": "Transformer"}


def _causes(s: Mapping[str, Any]) -> str:
    c = s.get("miss_causes")
    if not c:
        return "–"
    return " / ".join(str(c.get(k, 0)) for k in MISS_CAUSES) + f" of {s['misses']}"


def _witness_cell(w: Mapping[str, Any]) -> str:
    if not w.get("participants"):
        return "–"
    return f"{w['stalls']} ({_v(w.get('max_ms'))}){'' if w.get('fifo') else ' (no FIFO)'}"


def timing_table(docs: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown timing table from ``{arch: metrics/timing/<arch>.json document}``."""
    lines = [
        "# Concurrent 100 Hz inference and Stage 2 adaptation timing",
        "",
        "Machine-dependent figures (not committed, not compared by `dvc metrics diff`). Inference values",
        "are summarized across participants (mean ± SD of the per-participant mean and p99): the latency of",
        "the estimator's step (one raw sample in, one estimate out) and the sample-to-estimate time (the",
        "step's lateness behind its 10 ms tick plus its latency); the miss rate is pooled (sample-to-estimate",
        f"> {DEADLINE_MS:g} ms). Idle work: the estimator's idle-time work before each step (the deferred",
        "part of the kernel and the warm passes, `timing.idle`), per step; Core busy: the inference core's",
        "awake share of each 10 ms period. Misses by cause: the other core stopped too (the stall witness,",
        "a 500 Hz SCHED_FIFO probe on the worker core, could not run for ≥ 5 ms during the miss: the whole",
        "machine stalled), else (`StallProbe`) a major page fault in the loop, a run-queue wait ≥ 1 ms",
        "(another task, or the host while queued), the core's steal counter advanced (the host ran",
        "something else), or none of these; Faults: the loop's major page faults; Host steal: the time the",
        "hypervisor took the inference core during the replays (all participants); Other-core stalls: the",
        "witness's stalls ≥ 5 ms over the replays (with a miss or not), and the longest.",
        "Adaptation times are pooled across triggered updates.",
        "",
        "| Model | Backend | Worker | Mean (ms) | p99 (ms) | Sample→estimate p99 (ms) | Miss (%) | "
        "Misses: machine / fault / run queue / steal / other | Faults | Host steal (ms) | Other-core stalls (max ms) | "
        "Idle work (ms) | Core busy (%) | Adapt. mean (ms) | Adapt. p99 | Adapt. max | Updates | "
        "Skipped (rej./sup.) | Late | Backlog |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    notes = []
    for arch, doc in docs.items():
        for backend, b in doc.get("backends", {}).items():
            s = b["summary"]
            a = s["adaptation_ms"]
            up = s["updates"]
            lines.append(
                f"| {ARCH_NAMES.get(arch, arch)} | {backend} | {doc.get('settings', {}).get('worker', '?')} | "
                f"{_pm(s['inference_mean_ms'], '.3f')} | {_pm(s['inference_p99_ms'], '.3f')} | "
                f"{_pm(s.get('sample_to_estimate_p99_ms', {}), '.3f')} | "
                f"{_v(s['miss_pct'], '.2f')} | {_causes(s)} | {s.get('major_faults', '–')} | "
                f"{_v(s.get('host_steal_ms'), '.0f')} | {_witness_cell(s.get('witness', {}))} | "
                f"{_pm(s.get('idle_work_ms', {}), '.3f')} | "
                f"{_pm(s.get('busy_pct', {}), '.1f')} | {_pm(a, '.1f')} | {_v(a['p99'])} | {_v(a['max'])} | "
                f"{up['triggered']} | {up['skipped']} ({up['rejected']}/{up['superseded']}) | {up['late']} | "
                f"{s['backlog_max']} |")
        st = doc.get("settings", {})
        m = doc.get("machine", {})
        notes.append(f"- {ARCH_NAMES.get(arch, arch)}: {st.get('participants', '?')} participants, "
                     f"{'whole replay' if st.get('duration_s') is None else str(st.get('duration_s')) + ' s each'}, "
                     f"pacing {'100 Hz' if st.get('pacing') else 'off'}, warm-up {st.get('warmup_s')} s, "
                     f"idle {st.get('idle', '?')} (lead {st.get('idle_lead_s', '?')} s), "
                     f"affinity {st.get('affinity')}, real-time priority {st.get('rt_priority') or 'none'}, "
                     f"memory {'locked' if st.get('lock_memory') else 'not locked'}, "
                     f"load {st.get('load') or 'none'}; {m.get('cpu')} "
                     f"({m.get('usable_cores')} usable cores, load average at start {m.get('load_average')}).")
    return "\n".join(lines + [""] + notes) + "\n"


__all__ = ["machine", "participant_stats", "summarize", "timing_table"]
