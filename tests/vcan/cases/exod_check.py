"""Checks of the cases that run exod itself on the CAN rig (11-13). Python stdlib only.

    exod_check.py closed-loop DIR PERIOD_S SECONDS CONTROL_DT_S [TOLERANCE]
    exod_check.py faults      DIR PERIOD_S FAULT_CODE...
    exod_check.py sigstop     DIR PERIOD_S STOPPED_NS CONSUMER_S WATCHDOG_S
    exod_check.py python-drive DIR PERIOD_S
    exod_check.py clean-exit  DIR sim|python SIGNAL_NS
    exod_check.py drive-limit DIR sim|python LIMIT_PER_MILLE
    exod_check.py lost-master DIR sim|python KILL_NS

DIR holds bus.log (every frame on the bus, candump -L, recorded by exo-rig-sim), state.csv
(exod's state samples as exo-logger recorded and exported them), stats.json (exod's
--stats-json) and, for closed-loop, sim/summary.json (`exod simulate` on the same config and
scenario). Frame parsing and the per-SYNC grouping are can_check.py's.
"""

import csv
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from can_check import (  # noqa: E402
    FAILED, check, finish, frames_per_sync, interval_stats, load, measured, operation_enabled, parse, per_sync, rpdo,
    rpdo_after_tpdos, run_commands, safe, statusword)

SYNC = 0x080
RPDO1 = 0x201
NMT_START = ("000#0101", "000#0102")


def stops(r):
    """An RPDO1 (controlword, torque) that commands zero torque or a disable."""
    cw, torque = r
    return torque == 0 or cw & 0x0F != 0x0F


def driving(r):
    """An RPDO1 that keeps Operation enabled with a torque."""
    cw, torque = r
    return torque != 0 and cw & 0x0F == 0x0F


def states(d):
    with open(f"{d}/state.csv") as f:
        return list(csv.DictReader(f))


def loop_frames(d):
    """The frames from NMT Start on: exod's control loop sends one SYNC per cycle from there,
    so the n-th SYNC is the SYNC of cycle n (state.csv's `seq`)."""
    frames = parse(f"{d}/bus.log")
    t_start = max(f.t for f in frames if f.text in NMT_START)
    return [f for f in frames if f.t >= t_start]


def rpdo_per_cycle(frames):
    """{cycle: (controlword, torque)} of the RPDO1 exod sent after that cycle's SYNC."""
    out = {}
    for n, ids_frames in enumerate(frames_per_sync(frames), start=1):
        r = [rpdo(f) for f in ids_frames if f.id == RPDO1]
        if r:
            out[n] = r[0]
    return out


def capture_checks(d, frames, period_s, stats, rows):
    """One SYNC per cycle on exod's schedule at the configured period (the loop's and the
    shutdown's), exactly one RPDO1 after each.

    The period is checked against exod's own schedule in the same run, not against the wall
    clock: every state sample's time is its cycle's deadline, so consecutive samples are a whole,
    positive number of configured periods apart (a stall of k periods skips k), and the capture's
    SYNC n (kernel receive time) must keep to that schedule, late at most by exod's own worst
    wake-up plus compute time of this run. A loaded host (or a TCG guest) stretches the periods
    it misses; it cannot make SYNCs drift off the schedule or exod's period differ from the
    configured one."""
    syncs = [f.t for f in frames if f.id == SYNC]
    cycles = stats["cycles"] + stats["shutdown"]["cycles"]
    check(len(syncs) == cycles, f"{len(syncs)} SYNCs on the bus for {cycles} cycles of exod (its shutdown's included)")
    between = per_sync(frames)[:-1]
    one = sum(1 for ids in between if ids.count(RPDO1) == 1)
    check(one == len(between), f"{len(between) - one} of {len(between)} SYNC periods without exactly one RPDO1")
    period_ns = round(period_s * 1e9)
    sched = [(int(r["seq"]), int(r["monotonic_ns"])) for r in rows]
    steps = [(nb - na, b - a) for (na, a), (nb, b) in zip(sched, sched[1:])]
    off = [(dn, dt) for dn, dt in steps if dn != 1 or dt <= 0 or dt % period_ns]
    check(not off, f"{len(off)} consecutive samples not a whole number of {period_ns} ns periods apart: {off[:3]}")
    # SYNC n after the deadline of cycle n: the offset (the clocks differ: candump stamps
    # CLOCK_REALTIME) may vary by no more than exod's worst wake-up + compute of this run.
    # The stats leave out the loop's first WARMUP_CYCLES (200), so does this.
    lag = [syncs[n - 1] - t for n, t in sched if 200 < n <= len(syncs)]
    spread = max(lag) - min(lag) if lag else None
    allowed = stats["wake_latency_ns"]["max"] + stats["compute_ns"]["max"]
    check(spread is not None and spread <= allowed,
          f"SYNCs off exod's schedule by up to {spread} ns (its worst wake-up + compute: {allowed} ns)")
    iv = interval_stats(syncs, period_s)
    median_us = sorted((b - a) / 1000.0 for a, b in zip(syncs, syncs[1:]))[len(syncs) // 2 - 1]
    return iv, median_us, f"{one}/{len(between)}", spread


# Cycles after a late period (the law stepped on a held measurement: exod flagged the reading
# held, or its RPDO1 went out before the cycle's TPDOs were in) until the run is the same experiment as `exod simulate` again: the error a
# burst of held measurements causes takes the law more than 120 cycles to work off (a TCG run:
# 1.21 times simulate's error 120 cycles after, 1.02 from 150 on).
SETTLE_CYCLES = 200
# Fewest such cycles the comparison needs (0.5 s of the trajectory).
MIN_FRESH = 500
# In the VM, a run with fewer than this share of its tracked samples fresh is not compared (SKIP):
# the errors compared are hundredths of a degree and vary along the trajectory, so a small
# scattered subset is not the experiment either. A TCG run with 156 late periods spread over
# its window left 889 fresh samples, which compared at 1.50, while its whole window compared at
# 0.999 and its 1000-sample blocks at 0.63-2.33; the quiet run before it had 7368 fresh, 1.021.
MIN_FRESH_SHARE_VM = 0.5
# In the VM, a run with this share of late periods in its tracked window is not compared (SKIP):
# at host load 10-14 a run had 39 % and the law, stepping on held measurements, ran into the
# over-speed limit (the safety layer cut, as it must).
MAX_LATE_SHARE_VM = 0.10


def cmd_closed_loop(d, period_s, seconds, control_dt_s, tolerance="0.05"):
    """exod on the CAN rig tracks as `exod simulate` predicts: over the first SECONDS of the
    trajectory (SECONDS / CONTROL_DT_S samples), the RMS error of the samples whose measurements
    were fresh (no late period in the SETTLE_CYCLES before) within TOLERANCE (5 %) of
    simulate's over the same samples. Natively that is nearly every sample; on a loaded host or
    in a TCG guest, whose stalls make TPDOs miss their deadline, the late periods differ from run
    to run and the run is only the same experiment where they are absent. The RMS over every
    sample is printed, not checked. In the VM a run with MAX_LATE_SHARE_VM of its tracked periods
    late is not that experiment at all: its tracking (samples, faults, comparison) is SKIPPED
    (exit 77 if nothing else failed), the capture still checked; so is the comparison of a run
    with fewer than MIN_FRESH_SHARE_VM of its samples fresh."""
    period_s, seconds, dt, tol = float(period_s), float(seconds), float(control_dt_s), float(tolerance)
    stats = load(f"{d}/stats.json")
    rows = states(d)
    tracking = [r for r in rows if r["j0_tracking"] == "1" and r["mode"] == "enabled"]
    n = int(round(seconds / dt))
    window = tracking[:n]
    seqs = [int(r["seq"]) for r in window]
    frames = loop_frames(d)
    iv, median_us, one, spread = capture_checks(d, frames, period_s, stats, rows)
    torques = [t for _, t in rpdo_per_cycle(frames).values()]
    late = [c for c, ids in enumerate(per_sync(frames), start=1) if RPDO1 in ids and not rpdo_after_tpdos(ids)]
    # The capture shows an RPDO1 sent before the TPDOs; exod itself knows every cycle whose law
    # stepped on a held reading (j0_held: its TPDOs missed the receive deadline), including those
    # whose TPDOs landed between that deadline and the RPDO1 (a TCG stall there), which the
    # capture's order calls in time (a run with 41 such late periods and 358 overruns compared
    # at 1.48 on the capture's count alone).
    held = {int(r["seq"]) for r in rows if r.get("j0_held") == "1"}
    late_set, window_cycles = set(late) | held, set(seqs)
    late_share = len(late_set & window_cycles) / max(1, len(window))
    fault_bits = sorted({int(r["fault_bits"]) for r in rows} - {0})
    skipped = os.environ.get("VCAN_MODE") == "vm" and late_share >= MAX_LATE_SHARE_VM
    fresh, rms_fresh, sim_fresh, ratio, rms_all, sim_all, can_e = [], 0.0, 0.0, float("nan"), 0.0, 0.0, [0.0]
    if skipped:
        print(f"SKIP: the tracking comparison: {late_share:.0%} of the {len(window)} tracked periods had their RPDO1 "
              f"before the TPDOs (a comparison needs under {MAX_LATE_SHARE_VM:.0%}); fault bits {fault_bits}")
    else:
        check(len(tracking) >= n, f"only {len(tracking)} tracking samples recorded, need {n}")
        check(all(b == a + 1 for a, b in zip(seqs, seqs[1:])), "the recorded tracking samples are not contiguous")
        check(not fault_bits, f"a fault was raised: {fault_bits}")
        summary = load(f"{d}/sim/summary.json")
        runs = summary["runs"] if isinstance(summary, dict) and "runs" in summary else summary
        sim = [r for r in runs if r["controller"] == "sosmcc" and r["scenario"] == "matched"]
        check(len(sim) == 1, "no matched/sosmcc run in sim/summary.json")
        with open(f"{d}/sim/matched_sosmcc.csv") as f:
            sim_e = [float(r["e_deg"]) for r in csv.DictReader(f)]
        check(len(sim_e) >= len(window), f"simulate wrote {len(sim_e)} samples, need {len(window)}")
        since_late = SETTLE_CYCLES
        for c in range(seqs[0] - SETTLE_CYCLES, seqs[-1] + 1) if seqs else ():
            since_late = 0 if c in late_set else since_late + 1
            if c in window_cycles and since_late >= SETTLE_CYCLES:
                fresh.append(c - seqs[0])
        rms = lambda e: math.sqrt(sum(x * x for x in e) / max(1, len(e)))  # noqa: E731
        can_e = [math.degrees(float(r["j0_e1"])) for r in window] or [0.0]
        rms_all, sim_all = rms(can_e), rms(sim_e[:len(window)])
        rms_fresh, sim_fresh = rms([can_e[i] for i in fresh]), rms([sim_e[i] for i in fresh])
        ratio = rms_fresh / sim_fresh if sim_fresh else float("nan")
        if os.environ.get("VCAN_MODE") == "vm" and len(fresh) < MIN_FRESH_SHARE_VM * len(window):
            skipped = True
            print(f"SKIP: the tracking comparison: {len(fresh)} of the {len(window)} tracked samples had fresh "
                  f"measurements for {SETTLE_CYCLES} cycles (a comparison needs {MIN_FRESH_SHARE_VM:.0%}); "
                  f"{len(late_set & window_cycles)} late periods")
        elif check(len(fresh) >= MIN_FRESH, f"only {len(fresh)} of {len(window)} samples with fresh measurements for "
                   f"{SETTLE_CYCLES} cycles (need {MIN_FRESH}): too many late periods to compare with simulate"):
            check(abs(ratio - 1.0) <= tol, f"RMS error {rms_fresh:.5f}° on the CAN rig vs {sim_fresh:.5f}° simulated "
                  f"over the {len(fresh)} fresh samples (ratio {ratio:.3f}, allowed ±{tol:.0%})")
    measured(rms_error_deg=round(rms_all, 5), simulate_rms_error_deg=round(sim_all, 5),
             ratio_all=round(rms_all / sim_all, 4) if sim_all else None, fresh_samples=len(fresh),
             rms_error_fresh_deg=round(rms_fresh, 5), simulate_rms_error_fresh_deg=round(sim_fresh, 5),
             ratio=round(ratio, 4), tolerance=tol, samples=len(window), late_share=round(late_share, 3),
             late_periods_in_window=len(late_set & window_cycles), held_in_window=len(held & window_cycles),
             late_rpdo1_in_window=len(set(late) & window_cycles), fault_bits=fault_bits,
             max_abs_error_deg=round(max(abs(e) for e in can_e), 4), sync_interval=iv, sync_median_us=median_us,
             sync_schedule_spread_ns=spread, one_rpdo1_per_sync=one, cycles=stats["cycles"],
             overruns=stats["overruns"], max_abs_torque_per_mille=max(abs(t) for t in torques) if torques else None)
    if skipped and not FAILED:
        print("the capture checks passed; the tracking comparison skipped")
        sys.exit(77)
    finish()


def cmd_faults(d, period_s, *codes):
    """Each fault in CODES is raised, in this order (cycles non-decreasing: one cause may trip
    several, a slipped encoder is a jump and then a disagreement); the RPDO1 of the detecting
    cycle (the first frame exod puts on the bus after it saw the cause) commands zero torque or a
    disable; the one before it drove the knee, unless an earlier fault already stopped it; and
    every RPDO1 until the fault is reset commands zero torque or a disable."""
    codes = [int(c) for c in codes]
    stats = load(f"{d}/stats.json")
    rows = states(d)
    frames = loop_frames(d)
    capture_checks(d, frames, float(period_s), stats, rows)
    rp = rpdo_per_cycle(frames)
    raised = []  # (cycle, new bits)
    prev = 0
    for r in rows:
        bits = int(r["fault_bits"])
        if bits & ~prev:
            raised.append((int(r["seq"]), bits & ~prev))
        prev = bits
    names = [[b for b in range(32) if new >> b & 1] for _, new in raised]
    first = {}
    for cycle, new in raised:
        for b in range(32):
            if new >> b & 1 and b not in first:
                first[b] = cycle
    order = [first.get(c) for c in codes]
    check(all(c is not None for c in order) and order == sorted(order),
          f"faults raised {names} at cycles {[c for c, _ in raised]}, expected {codes} in this order")
    bits_at = {int(r["seq"]): int(r["fault_bits"]) for r in rows}
    results = []
    for code in codes:
        cycle = first.get(code)
        if cycle is None:
            continue
        at, before = rp.get(cycle), rp.get(cycle - 1)
        check(at is not None and stops(at), f"fault {code}: RPDO1 of the detecting cycle {cycle} is {at}: neither zero torque nor a disable")
        already = bits_at.get(cycle - 1, 0)
        if not already:
            check(before is not None and driving(before), f"fault {code}: exod was not driving before it ({before})")
        # Until the reset (the first sample without the bit), every RPDO1 is safe.
        later = [int(r["seq"]) for r in rows if int(r["seq"]) > cycle and not int(r["fault_bits"]) >> code & 1]
        until = later[0] if later else max(rp) + 1
        unsafe = [c for c in range(cycle, until) if c in rp and not stops(rp[c])]
        check(not unsafe, f"fault {code}: RPDO1s with torque in cycles {unsafe[:5]} before the reset")
        with_it = [new for c, new in raised if c == cycle][0]
        results.append({"code": code, "cycle": cycle, "raised_with": [b for b in range(32) if with_it >> b & 1],
                        "already_latched": [b for b in range(32) if already >> b & 1],
                        "rpdo1_detecting_cycle": at, "rpdo1_before": before, "safe_cycles_until_reset": until - cycle})
    measured(faults=results, cycles=stats["cycles"], overruns=stats["overruns"])
    finish()


def cmd_sigstop(d, period_s, stopped_ns, consumer_s, watchdog_s):
    """exod SIGSTOPped at STOPPED_NS (wall clock, the capture's clock): the drive faults on its
    own heartbeat consumer (EMCY 0x8130) before WATCHDOG_S has passed, and after SIGCONT no RPDO1
    is unsafe and the drive never returns to Operation enabled."""
    stopped, consumer, watchdog = int(stopped_ns), float(consumer_s), float(watchdog_s)
    frames = loop_frames(d)
    before = [f for f in frames if f.t < stopped]
    after = [f for f in frames if f.t >= stopped]
    emcy = lambda f: f.id == 0x081 and len(f.data) >= 2 and int.from_bytes(f.data[0:2], "little") == 0x8130  # noqa: E731
    check(not any(emcy(f) for f in before), "the drive's heartbeat consumer tripped before the SIGSTOP")
    check(any(operation_enabled(statusword(f)) for f in before), "the drive was not in Operation enabled before the SIGSTOP")
    trips = [f for f in after if emcy(f)]
    check(bool(trips), "no EMCY 0x8130 (heartbeat consumer) from the drive after the SIGSTOP")
    dt = (trips[0].t - stopped) / 1e9 if trips else float("nan")
    check(dt < watchdog, f"the drive stopped {dt:.3f} s after the SIGSTOP, not before systemd's watchdog ({watchdog} s)")
    # exod may finish a cycle or two between `date` and the signal; from the trip on it is frozen
    # or, resumed, must see the fault.
    tripped = [f for f in after if trips and f.t > trips[0].t]
    unsafe = [f for f in tripped if f.id == RPDO1 and not safe(rpdo(f))]
    check(not unsafe, f"{len(unsafe)} unsafe RPDO1s after the drive faulted, first {unsafe[:1]}")
    again = [f for f in tripped if operation_enabled(statusword(f))]
    check(not again, f"the drive returned to Operation enabled after the SIGSTOP ({again[:1]})")
    rows = states(d)
    bits = max((int(r["fault_bits"]) for r in rows), default=0)
    check(bits >> 3 & 1 == 1, f"exod did not latch the drive fault after SIGCONT (fault bits {bits:#x})")
    syncs = [f.t for f in after if f.id == SYNC]
    stall = max((b - a for a, b in zip(syncs, syncs[1:])), default=0) / 1e9
    measured(stop_to_drive_fault_s=round(dt, 4), consumer_s=consumer, watchdog_s=watchdog,
             margin_s=round(watchdog - dt, 4), fault_bits_after_resume=bits, exod_silent_s=round(stall, 3))
    finish()


def cmd_python_drive(d, period_s):
    """exod brought up the independent stack's nodes, enabled the drive and tracked with it: no
    fault, the drive in Operation enabled, torque commanded and reported, a small error."""
    stats = load(f"{d}/stats.json")
    rows = states(d)
    frames = loop_frames(d)
    capture_checks(d, frames, float(period_s), stats, rows)
    check(all(r["fault_bits"] == "0" for r in rows), "a fault was raised")
    check(any(operation_enabled(statusword(f)) for f in frames), "the Python drive never reported Operation enabled")
    moving = [rpdo(f) for f in frames if f.id == RPDO1 and rpdo(f) and rpdo(f)[1] != 0]
    check(len(moving) > 100, f"only {len(moving)} RPDO1 with torque")
    tq = [f for f in frames if f.id == 0x281 and len(f.data) == 6 and f.data[4:6] != b"\0\0"]
    check(len(tq) > 100, "the Python drive never reported a torque actual")
    # Scored while enabled: the controlled stop at the end ramps the torque away on purpose.
    tracking = [r for r in rows if r["j0_tracking"] == "1" and r["mode"] == "enabled"]
    check(len(tracking) > 800, f"only {len(tracking)} tracking samples")
    rms = math.degrees(math.sqrt(sum(float(r["j0_e1"]) ** 2 for r in tracking) / max(1, len(tracking))))
    check(rms < 1.0, f"RMS tracking error {rms:.4f}° (want < 1°)")
    measured(rms_error_deg=round(rms, 5), tracking_samples=len(tracking), rpdos_with_torque=len(moving),
             cycles=stats["cycles"], overruns=stats["overruns"])
    finish()


EXOD_IDS = (0x000, SYNC, RPDO1, 0x77F)
PRE_OPERATIONAL = ["000#8001", "000#8002"]


def drive_summary(d, backend):
    """(final state, faults, quick stops, largest applied torque in per mille) of the drive, from
    exo-rig-sim's sim.json or canopen_drive.py's py.json."""
    if backend == "sim":
        j = load(f"{d}/sim.json")["joints"][0]
        return j["state"], j["faults"], j["quick_stops"], j["max_abs_torque_per_mille"]
    p = load(f"{d}/py.json")
    names = {"sod": "Switch on disabled", "oe": "Operation enabled", "qsa": "Quick stop active", "fault": "Fault"}
    return names.get(p["final_state"], p["final_state"]), p["faults"], p["quick_stops"], p["max_abs_torque_per_mille"]


def switch_on_disabled(sw):
    return sw is not None and sw & 0x4F == 0x40


def cmd_clean_exit(d, backend, signal_ns):
    """After SIGNAL_NS (SIGTERM or SIGINT): the drive was driven before it; exod's last frames are
    NMT Enter pre-operational to the drive and the encoder; the RPDO1s right before them are
    Disable voltage with zero torque, and the drive's statusword showed Switch on disabled after
    the first of them; both nodes then report pre-operational; the drive ends disabled, not
    faulted; exod counted its shutdown cycles and every drive confirmed."""
    t_sig = int(signal_ns)
    stats = load(f"{d}/stats.json")
    frames = loop_frames(d)
    before = [f for f in frames if f.t < t_sig]
    check(any(driving(rpdo(f)) for f in before if f.id == RPDO1), "exod was not driving the knee before the signal")
    check(any(operation_enabled(statusword(f)) for f in before), "the drive was not in Operation enabled before the signal")
    # exod's last two frames are the two NMT commands: nothing of exod's (SYNC, RPDO1, heartbeat)
    # follows them on the bus.
    ours = [f for f in frames if f.id in EXOD_IDS]
    last = [f.text for f in ours[-2:]]
    check(last == PRE_OPERATIONAL, f"exod's last frames are {last}, not NMT Enter pre-operational {PRE_OPERATIONAL}")
    t_nmt = ours[-2].t if len(ours) >= 2 else 0
    rpdos = [f for f in ours if f.id == RPDO1]
    tail = []
    for f in reversed(rpdos):
        if rpdo(f) != (0, 0):
            break
        tail.insert(0, f)
    check(bool(tail) and tail[0].t >= t_sig, "no Disable voltage with zero torque after the signal, before the NMT")
    t_disable = tail[0].t if tail else t_nmt
    confirm = [f for f in frames if t_disable < f.t < t_nmt and switch_on_disabled(statusword(f))]
    # What the nodes said after exod's last NMT command (to the drive, then the encoder).
    later = [f for f in frames if f.t > ours[-1].t] if ours else []
    check(bool(confirm), "no statusword showing Switch on disabled between the first Disable voltage and the NMT")
    for node in (1, 2):
        hb = [f for f in later if f.id == 0x700 + node]
        # One heartbeat may have been on its way when the NMT arrived (the Python drive sends it
        # from another thread): from the node's second heartbeat on, every one says pre-operational.
        check(len(hb) >= 2 and all(f.data == b"\x7f" for f in hb[1:]), f"node {node} does not report pre-operational after the NMT: {hb[:3]}")
    # A node that says pre-operational sends no PDO. (Its answer to exod's last SYNC may still
    # follow exod's NMT on the bus: exod sends the NMT once the drive's statusword confirms, and
    # a stalled node's remaining TPDOs of that SYNC can come after it.)
    for node, tpdos in ((1, (0x181, 0x281)), (2, (0x182,))):
        pre_op = next((f.t for f in later if f.id == 0x700 + node and f.data == b"\x7f"), None)
        after = [f for f in later if pre_op is not None and f.t > pre_op and f.id in tpdos]
        check(not after, f"node {node} sent TPDOs after it reported pre-operational: {after[:3]}")
    state, faults, _, _ = drive_summary(d, backend)
    check(state == "Switch on disabled" and faults == 0, f"the drive ended {state!r} with {faults} fault(s)")
    sd = stats["shutdown"]
    check(sd["confirmed"] == sd["drives"] == 1, f"exod's shutdown report {sd}")
    ramp = [rpdo(f)[1] for f in rpdos if t_sig <= f.t < t_disable]
    measured(backend=backend, shutdown=sd, rpdo1_after_signal=len(ramp) + len(tail), disable_voltage_rpdo1=len(tail),
             first_switch_on_disabled_ms_after_disable=round((confirm[0].t - t_disable) / 1e6, 2) if confirm else None,
             nmt_ms_after_signal=round((t_nmt - t_sig) / 1e6, 1), final_state=state)
    finish()


def cmd_drive_limit(d, backend, limit_pm):
    """Bring-up wrote 0x6072 = LIMIT (and read it back), exod commanded more along the
    trajectory, and the drive never applied nor reported more than LIMIT."""
    limit = int(limit_pm)
    frames = parse(f"{d}/bus.log")
    write = f"601#2B726000{limit & 0xFF:02X}{limit >> 8:02X}0000"
    check(any(f.text == write for f in frames), f"bring-up did not write 0x6072 = {limit} ({write})")
    check(any(f.text.startswith("601#40726000") for f in frames), "bring-up did not read 0x6072 back")
    asked = max((abs(rpdo(f)[1]) for f in frames if rpdo(f)), default=0)
    check(asked > limit, f"exod never commanded more than the drive's limit ({asked} <= {limit} per mille)")
    actual = [int.from_bytes(f.data[4:6], "little", signed=True) for f in frames if f.id == 0x281 and len(f.data) == 6]
    worst = max((abs(t) for t in actual), default=0)
    check(worst == limit, f"the drive's torque actual peaked at {worst} per mille, the limit is {limit}")
    state, faults, _, applied = drive_summary(d, backend)
    check(applied <= limit, f"the drive applied {applied} per mille, the limit is {limit}")
    measured(backend=backend, limit_per_mille=limit, largest_commanded_per_mille=asked, largest_actual_per_mille=worst,
             largest_applied_per_mille=applied, final_state=state)
    finish()


def cmd_lost_master(d, backend, kill_ns):
    """exod SIGKILLed at KILL_NS while the drive was in Operation enabled: the drive's heartbeat
    consumer sends EMCY 0x8130 and, as 0x6007 = 3 says, the drive quick-stops and (0x605A = 2)
    ends in Switch on disabled, not in Fault; the SDO read of 0x6041 after it shows 0x0250."""
    t_kill = int(kill_ns)
    frames = parse(f"{d}/bus.log")
    check(any(operation_enabled(statusword(f)) for f in frames if f.t < t_kill), "the drive was not in Operation enabled before the kill")
    check("601#2B07600003000000" in [f.text for f in frames], "bring-up did not write 0x6007 = 3 (quick stop)")
    emcy = [f for f in frames if f.t > t_kill and f.id == 0x081 and f.data[:2] == b"\x30\x81"]
    check(bool(emcy), "no EMCY 0x8130 from the drive after the kill")
    sw = [f.text for f in frames if f.id == 0x581 and f.text.startswith("581#4B416000")]
    check(sw[-1:] == ["581#4B41600050020000"], f"0x6041 after the quick stop: {sw[-1:]} (want 0x0250, Switch on disabled)")
    state, faults, quick_stops, _ = drive_summary(d, backend)
    check(quick_stops == 1 and faults == 0 and state == "Switch on disabled",
          f"the drive: {quick_stops} quick stop(s), {faults} fault(s), ends {state!r}")
    measured(backend=backend, kill_to_emcy_ms=round((emcy[0].t - t_kill) / 1e6, 1) if emcy else None,
             quick_stops=quick_stops, faults=faults, final_state=state)
    finish()


def main():
    cmds = {"closed-loop": cmd_closed_loop, "faults": cmd_faults, "sigstop": cmd_sigstop,
            "python-drive": cmd_python_drive, "clean-exit": cmd_clean_exit, "drive-limit": cmd_drive_limit,
            "lost-master": cmd_lost_master}
    run_commands(cmds, __doc__)


if __name__ == "__main__":
    main()
