"""One CPU for one lockstep chain (bridge.cpu_affinity): the policy's words, the claims that keep
concurrent runs on different CPUs, and the pin a started program gets."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from bridge.cpu_affinity import claim_cpu, cpu_idle_ticks, idlest_first, parse_cpu_policy

ALLOWED = sorted(os.sched_getaffinity(0))


def test_the_policy_is_auto_off_or_a_cpu_this_process_may_use():
    assert parse_cpu_policy("auto") == "auto"
    assert parse_cpu_policy(" OFF ") == "off"
    assert parse_cpu_policy(str(ALLOWED[-1])) == ALLOWED[-1]
    with pytest.raises(ValueError, match="expected auto, off or a CPU number, found 'fast'"):
        parse_cpu_policy("fast")
    with pytest.raises(ValueError, match=r"CPU 4096 is not one this process may use \(CPUs "):
        parse_cpu_policy("4096")
    with pytest.raises(ValueError, match="CPU -1 is not one"):
        parse_cpu_policy("-1")


def test_off_never_pins_and_a_number_always_does(tmp_path):
    assert claim_cpu("off", tmp_path).cpu is None
    claim = claim_cpu(ALLOWED[0], tmp_path)
    assert claim.cpu == ALLOWED[0] and not list(tmp_path.iterdir())  # the user's choice: no claim taken


def test_concurrent_claims_get_different_cpus_until_none_is_left_then_a_released_one_is_free(tmp_path):
    claims = [claim_cpu("auto", tmp_path) for _ in range(len(ALLOWED) + 1)]
    try:
        if len(ALLOWED) < 2:
            assert all(c.cpu is None and "one CPU only" in c.reason for c in claims)
            return
        got = [c.cpu for c in claims[:-1]]
        assert sorted(got) == ALLOWED  # each CPU once
        assert claims[-1].cpu is None and "claimed by another run: not pinned" in claims[-1].reason
        freed = claims[0].cpu
        claims[0].release()
        again = claim_cpu("auto", tmp_path)
        assert again.cpu == freed
        again.release()
    finally:
        for c in claims:
            c.release()


def test_a_claim_held_by_another_process_is_respected_and_freed_when_that_process_is_killed(tmp_path):
    if len(ALLOWED) < 2:
        assert claim_cpu("auto", tmp_path).cpu is None
        return
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from pathlib import Path
        from bridge.cpu_affinity import claim_cpu
        c = claim_cpu("auto", Path({str(tmp_path)!r}))
        print(c.cpu, flush=True)
        time.sleep(30)
    """)], stdout=subprocess.PIPE, text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    try:
        held = int(holder.stdout.readline())
        mine = claim_cpu("auto", tmp_path)
        assert mine.cpu is not None and mine.cpu != held
        mine.release()
        holder.send_signal(signal.SIGKILL)  # no clean-up in the holder: the kernel drops its flock
        holder.wait(10)
        claims = [claim_cpu("auto", tmp_path) for _ in ALLOWED]
        assert held in [c.cpu for c in claims]
        for c in claims:
            c.release()
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait(10)
        holder.stdout.close()


CHILD = textwrap.dedent("""
    import os, sys, threading, time
    sys.stdin.readline()  # pinned meanwhile
    out = []
    t = threading.Thread(target=lambda: out.append(sorted(os.sched_getaffinity(0))))
    t.start(); t.join()
    print(sorted(os.sched_getaffinity(0)), out[0], flush=True)
""")


def test_pin_moves_a_running_program_and_the_threads_it_starts_afterwards_inherit_it(tmp_path):
    cpu = ALLOWED[-1]
    claim = claim_cpu(cpu, tmp_path)
    p = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        claim.observe("before", p.pid)
        assert claim.programs["before"] == ALLOWED  # started where the scheduler likes
        claim.pin("program", p.pid)
        assert claim.programs["program"] == [cpu] and claim.failed == []  # read back
        p.stdin.write("\n")
        p.stdin.flush()
        assert p.stdout.readline().strip() == f"{[cpu]} {[cpu]}"  # its main thread, and a thread started later
    finally:
        p.kill()
        p.wait(10)
        p.stdin.close()
        p.stdout.close()
    claim.observe("gone", p.pid)  # a program that has exited is left out, not an error
    assert "gone" not in claim.programs


def test_preexec_starts_a_program_on_the_claimed_cpu_after_its_own_set_up(tmp_path):
    claim = claim_cpu(ALLOWED[-1], tmp_path)
    # ``then`` (here: a process group of its own) runs too
    out = subprocess.run([sys.executable, "-c",
                          "import os; print(sorted(os.sched_getaffinity(0)), os.getpgrp() == os.getpid())"],
                         capture_output=True, text=True, timeout=30, preexec_fn=claim.preexec(lambda: os.setpgid(0, 0)))
    assert out.stdout.strip() == f"[{ALLOWED[-1]}] True"


def test_an_unclaimed_pin_moves_nothing_and_still_records_where_the_program_runs(tmp_path):
    claim = claim_cpu("off", tmp_path)
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(5)"])
    try:
        claim.pin("sleeper", p.pid)
        assert claim.as_dict()["programs"] == {"sleeper": ALLOWED} and claim.as_dict()["pinned_to"] is None
    finally:
        p.kill()
        p.wait(10)


def test_the_idlest_cpu_since_a_reading_comes_first_and_a_claim_tries_that_order(tmp_path):
    assert idlest_first({0: 100, 1: 100, 2: 100}, {0: 150, 1: 190, 2: 150}) == [1, 0, 2]
    if len(ALLOWED) < 2:
        return
    last = ALLOWED[-1]
    claim = claim_cpu("auto", tmp_path, prefer=[last])
    assert claim.cpu == last and "idlest first" in claim.reason
    claim.release()


def test_a_cpu_kept_busy_by_other_work_comes_last(tmp_path):
    """Read from the kernel: a process spinning on one CPU for 0.6 s leaves that CPU hardly idle, so
    ``idlest_first`` puts it behind any CPU idle for more than that."""
    if len(ALLOWED) < 2:
        assert len(cpu_idle_ticks()) >= 1
        return
    busy = ALLOWED[0]
    before = cpu_idle_ticks()
    spin = subprocess.Popen([sys.executable, "-c", "import time\nt = time.time()\nwhile time.time() - t < 0.6: pass"],
                            preexec_fn=lambda: os.sched_setaffinity(0, {busy}))
    spin.wait(30)
    after = cpu_idle_ticks()
    assert set(idlest_first(before, after)) >= set(ALLOWED)
    # the spinning CPU was idle for at most half the spin (0.6 s = 60 ticks at 100 Hz), whatever else
    # ran on the others meanwhile
    hz = os.sysconf("SC_CLK_TCK")
    assert after[busy] - before[busy] <= 0.3 * hz, (busy, before, after)


def test_the_claims_live_in_the_lock_directory_the_environment_names(tmp_path, monkeypatch):
    from bridge.cpu_affinity import default_lock_dir

    monkeypatch.setenv("QUADLINK_CPU_LOCK_DIR", str(tmp_path / "locks"))
    assert default_lock_dir() == tmp_path / "locks"
    claim = claim_cpu("auto")
    try:
        if len(ALLOWED) >= 2:
            assert (tmp_path / "locks" / f"cpu{claim.cpu}.lock").exists()
    finally:
        claim.release()
    monkeypatch.delenv("QUADLINK_CPU_LOCK_DIR")
    assert default_lock_dir().name == f"quadlink-cpu-{os.getuid()}"


def test_a_cpu_this_process_may_not_use_is_not_claimed_and_a_failed_move_is_reported(tmp_path, monkeypatch):
    claim = claim_cpu(4096, tmp_path)
    assert claim.cpu is None and "not one this process may use" in claim.reason
    claim = claim_cpu(ALLOWED[0], tmp_path)
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(5)"])
    try:
        def refused(_tid, _cpus):  # what the kernel says for another user's process, or another cpuset
            raise PermissionError(1, "Operation not permitted")

        monkeypatch.setattr(os, "sched_setaffinity", refused)
        claim.pin("sleeper", p.pid)
        assert claim.programs["sleeper"] == ALLOWED  # read back: it did not move
        assert claim.as_dict()["not_moved"] == ["sleeper"] and "sleeper could not be moved" in claim.reason
    finally:
        p.kill()
        p.wait(10)
