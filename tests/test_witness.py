"""The stall witness (gaittools.runtime.witness): its process, the stalls it records (a stall made
by stopping it with SIGSTOP), the overlap with deadline misses, the platform check."""

from __future__ import annotations

import os
import signal
import sys
import time

import numpy as np
import pytest

from gaittools.runtime.witness import (
    MACHINE_STALL_MS,
    StallWitness,
    WitnessError,
    format_platform_check,
    overlapping_stall_ms,
    platform_check,
)

linux_only = pytest.mark.skipif(sys.platform != "linux", reason="SIGSTOP/SIGCONT and CPU affinity are Linux")


@linux_only
def test_the_witness_records_a_stall_of_its_core():
    core = max(os.sched_getaffinity(0))
    with StallWitness(core, period_s=0.001) as w:
        pid = w.pid
        assert os.sched_getaffinity(pid) == {core}
        time.sleep(0.2)
        t_stop = time.perf_counter()
        os.kill(pid, signal.SIGSTOP)  # its core "stops" for it: 40 ms without a wake-up
        time.sleep(0.04)
        os.kill(pid, signal.SIGCONT)
        t_cont = time.perf_counter()
        time.sleep(0.1)
    rep = w.report_
    assert w.pid is None and rep is not None and rep.core == core
    assert rep.fifo or any("SCHED_FIFO" in n for n in rep.notes)  # refused: said why
    assert rep.ticks > 200  # 1 kHz for ~0.35 s (less what the stop swallowed)
    st = rep.stalls()
    # the stop is one stall of about 40 ms, inside [t_stop, t_cont] (to the grid's 1 ms)
    big = st[(st[:, 1] - st[:, 0]) >= 0.03]
    assert big.shape[0] == 1
    assert t_stop - 0.002 <= big[0, 0] and big[0, 1] <= t_cont + 0.005
    s = rep.summary()
    assert s["stalls"] >= 1 and s["max_ms"] >= 30.0 and s["stall_min_ms"] == MACHINE_STALL_MS
    assert w.stop() is rep  # idempotent


def test_overlap_of_misses_and_stalls():
    stalls = np.array([[1.000, 1.020], [2.000, 2.006]])
    start = np.array([0.990, 1.019, 1.021, 1.990, 3.0])
    end = np.array([0.999, 1.030, 1.040, 2.000, 3.1])
    got = overlapping_stall_ms(start, end, stalls)
    assert np.allclose(got, [0.0, 20.0, 0.0, 6.0, 0.0])
    assert overlapping_stall_ms(start, end, np.zeros((0, 2))).tolist() == [0.0] * 5


def test_a_witness_that_cannot_start_is_an_error(monkeypatch):
    import gaittools.runtime.witness as wmod

    monkeypatch.setattr(wmod, "CHILD", wmod.CHILD.with_name("no_such_witness.py"))
    with pytest.raises(WitnessError, match="no ready line"):
        StallWitness(None).start()
    with pytest.raises(WitnessError, match="period"):
        StallWitness(None, period_s=0.5)
    with pytest.raises(WitnessError, match="not started"):
        StallWitness(None).stop()


@linux_only
def test_platform_check_runs_one_witness_per_core():
    cores = sorted(os.sched_getaffinity(0))
    doc = platform_check(cores, seconds=0.5, period_s=0.01, progress=False)
    assert sorted(doc["cores"]) == [str(c) for c in cores]
    for s in doc["cores"].values():
        assert 30 <= s["ticks"] <= 60 and s["stalls_ge_10ms"] <= s["late_ge_1ms"]
    assert 0 <= doc["stalls_on_every_core"] <= min(s["stalls"] for s in doc["cores"].values())
    text = format_platform_check(doc)
    assert "empty loop at 100 Hz" in text and f"core {cores[0]}" in text


@linux_only
def test_platform_check_command(tmp_path, capsys):
    import json

    from gaittools.cli import main

    out = tmp_path / "pc.json"
    assert main(["platform-check", "--seconds", "0.3", "--cores", str(max(os.sched_getaffinity(0))),
                 "--json", str(out)]) == 0
    assert "wake-ups" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert list(doc["cores"]) == [str(max(os.sched_getaffinity(0)))] and doc["period_ms"] == 10.0
    assert main(["platform-check", "--rate", "0"]) == 2
    assert "--rate" in capsys.readouterr().err


@linux_only
def test_a_spinning_witness_never_sleeps_and_refuses_a_fifo_priority():
    with pytest.raises(WitnessError, match="throttled"):
        StallWitness(None, rt_priority=1, spin=True)
    core = max(os.sched_getaffinity(0))
    doc = platform_check([core], seconds=0.4, period_s=0.01, spin=True, progress=False)
    s = doc["cores"][str(core)]
    assert doc["spin"] is True and doc["rt_priority"] is None and not s["fifo"]
    assert s["cpu_pct"] > 50.0  # busy-waiting: the core stays awake (sleeping it is ~0.5 %)
    assert "busy-waiting" in format_platform_check(doc)
