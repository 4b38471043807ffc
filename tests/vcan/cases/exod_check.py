"""Checks of the cases that run exod itself on the CAN rig (11-13). Python stdlib only.

    exod_check.py closed-loop DIR PERIOD_S SECONDS CONTROL_DT_S [TOLERANCE]
    exod_check.py start-after DIR CONTROL_DT_S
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


# In the VM, a run with this share of late periods in its tracked window is not compared (SKIP).
# A late period (the law stepped on a held measurement) kicks the knee onto another of the
# trajectories a tracking error of hundredths of a degree can take: blocks of 1000 samples of
# one run compared with simulate at 0.62-2.34, while the whole window, in runs with 0.1-1.6 %
# of their periods late, compared at 0.97-1.04. At host load 10-14 a run had 39 % late and the
# law ran into the over-speed limit (the safety layer cut, as it must).
MAX_LATE_SHARE_VM = 0.02


# The ensemble of `exod simulate` runs the rig's run is compared with: starts this many control
# steps either side of the rig's. At errors of hundredths of a degree the run is sensitive to
# where the disturbance meets the trajectory: simulate's own RMS over the 10 s ranged over
# 0.0449-0.0490° for starts 6 ms either side of a rig's (and 0.0488-0.0519° for another's).
ENSEMBLE_STEPS = 4


def trajectory_start(frames, rows):
    """Control steps from the drive's first Operation enabled in the capture's FRAMES (from
    `loop_frames`: SYNC n is exod's cycle n) to exod's first tracking sample in ROWS: the
    operator's round trip between `enable` and `start-trajectory`. The emulated drive counts its
    disturbance from that enable."""
    groups = frames_per_sync(frames)
    enabled = next((n for n, g in enumerate(groups, start=1) if any(operation_enabled(statusword(f)) for f in g)), None)
    tracking = next((int(r["seq"]) for r in rows if r["j0_tracking"] == "1" and r["mode"] == "enabled"), None)
    return None if enabled is None or tracking is None else tracking - enabled


def cmd_start_after(d, control_dt_s):
    """The `exod simulate --start-after` values of the ensemble, s, one per line."""
    k = trajectory_start(loop_frames(d), states(d))
    if k is None:
        sys.exit(f"{d}: the drive never reported Operation enabled or exod never tracked: no trajectory start")
    for i in range(max(0, k - ENSEMBLE_STEPS), k + ENSEMBLE_STEPS + 1):
        print(f"{i * float(control_dt_s):.6f}")


def cmd_closed_loop(d, period_s, seconds, control_dt_s, tolerance="0.05"):
    """exod on the CAN rig tracks as `exod simulate` predicts: over the first SECONDS of the
    trajectory (SECONDS / CONTROL_DT_S samples), its RMS error lies within the range of the RMS
    errors of simulate's runs on the same config whose trajectory starts as long after the enable
    as the rig's did, give or take ENSEMBLE_STEPS (sim/START/: the matched disturbance's step
    at 5 s after the enable meets the same point of the trajectory), widened by TOLERANCE (5 %).
    In the VM a run with MAX_LATE_SHARE_VM of its tracked periods late is not that experiment:
    its tracking (samples, faults, comparison) is SKIPPED (exit 77 if nothing else failed), the
    capture still checked."""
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
    # capture's order calls in time.
    held = {int(r["seq"]) for r in rows if r.get("j0_held") == "1"}
    late_set, window_cycles = set(late) | held, set(seqs)
    late_share = len(late_set & window_cycles) / max(1, len(window))
    fault_bits = sorted({int(r["fault_bits"]) for r in rows} - {0})
    skipped = os.environ.get("VCAN_MODE") == "vm" and late_share >= MAX_LATE_SHARE_VM
    rms = lambda e: math.sqrt(sum(x * x for x in e) / len(e)) if e else None  # noqa: E731
    # The rig's own figures, measured whether or not they are compared.
    can_e = [math.degrees(float(r["j0_e1"])) for r in window]
    rms_all, start = rms(can_e), trajectory_start(frames, rows)
    ratio, sim_all, ensemble = None, None, []
    if skipped:
        print(f"SKIP: the tracking comparison: {late_share:.1%} of the {len(window)} tracked periods were late "
              f"(a comparison needs under {MAX_LATE_SHARE_VM:.0%}); fault bits {fault_bits}")
    else:
        check(len(tracking) >= n, f"only {len(tracking)} tracking samples recorded, need {n}")
        check(all(b == a + 1 for a, b in zip(seqs, seqs[1:])), "the recorded tracking samples are not contiguous")
        check(not fault_bits, f"a fault was raised: {fault_bits}")
        for run in sorted(os.listdir(f"{d}/sim")):
            with open(f"{d}/sim/{run}/matched_sosmcc.csv") as f:
                sim_e = [float(r["e_deg"]) for r in csv.DictReader(f)][round(float(run) / dt):]
            check(len(sim_e) >= len(window), f"simulate --start-after {run} wrote {len(sim_e)} samples from the "
                  f"trajectory's start, need {len(window)}")
            ensemble.append(rms(sim_e[:len(window)]))
        check(len(ensemble) >= ENSEMBLE_STEPS + 1, f"{len(ensemble)} simulate runs in {d}/sim")
        if ensemble and rms_all is not None:
            low, high = min(ensemble), max(ensemble)
            sim_all = sum(ensemble) / len(ensemble)
            ratio = rms_all / sim_all
            check(low * (1 - tol) <= rms_all <= high * (1 + tol),
                  f"RMS error {rms_all:.5f}° on the CAN rig, simulate's {low:.5f}-{high:.5f}° over the "
                  f"{len(window)} tracked samples for starts {start}±{ENSEMBLE_STEPS} steps after the enable "
                  f"(allowed ±{tol:.0%} beyond; ratio to their mean {ratio:.3f})")
    r5 = lambda x, n=5: None if x is None else round(x, n)  # noqa: E731
    measured(rms_error_deg=r5(rms_all), simulate_rms_error_deg=r5(sim_all), ratio=r5(ratio, 4),
             simulate_rms_error_range_deg=[round(min(ensemble), 5), round(max(ensemble), 5)] if ensemble else None,
             tolerance=tol, samples=len(window), trajectory_start_steps=start, late_share=round(late_share, 3),
             late_periods_in_window=len(late_set & window_cycles), held_in_window=len(held & window_cycles),
             late_rpdo1_in_window=len(set(late) & window_cycles), fault_bits=fault_bits,
             max_abs_error_deg=r5(max((abs(e) for e in can_e), default=None), 4), sync_interval=iv, sync_median_us=median_us,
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


# How soon after exod's NMT a node must say pre-operational in its heartbeat: its heartbeat
# period (0.1 s) natively; in the VM the Python nodes, slow under TCG, took up to 0.37 s.
NMT_OBEY_S = 2.0 if os.environ.get("VCAN_MODE") == "vm" else 0.3


def cmd_clean_exit(d, backend, signal_ns):
    """After SIGNAL_NS (SIGTERM or SIGINT): the drive was driven before it; exod's last frames are
    NMT Enter pre-operational to the drive and the encoder; the RPDO1s right before them are
    Disable voltage with zero torque, and the drive's statusword showed Switch on disabled after
    the first of them; both nodes then report pre-operational (within NMT_OBEY_S) and stay so;
    the drive ends disabled, not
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
    obeyed_ms = {}
    for node in (1, 2):
        hb = [f for f in later if f.id == 0x700 + node]
        # The node's heartbeats turn pre-operational once and stay so, within NMT_OBEY_S: a
        # heartbeat may be on its way when the NMT arrives, and a node may take a while to act on
        # it (the Python drive sends its heartbeats from another thread; at host load 8 it went
        # on saying operational for 370 ms, three heartbeats).
        first = next((i for i, f in enumerate(hb) if f.data == b"\x7f"), None)
        check(first is not None and all(f.data == b"\x7f" for f in hb[first:]) and len(hb) - first >= 2,
              f"node {node} does not report pre-operational after the NMT, and stay so: {hb[:3]} ... {hb[-2:]}")
        if first is not None:
            obeyed_ms[node] = round((hb[first].t - ours[-1].t) / 1e6, 1)
            check(obeyed_ms[node] <= NMT_OBEY_S * 1e3, f"node {node} reported pre-operational {obeyed_ms[node]} ms after "
                  f"the NMT (allowed {NMT_OBEY_S} s)")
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
             nmt_ms_after_signal=round((t_nmt - t_sig) / 1e6, 1), pre_operational_ms_after_nmt=obeyed_ms,
             final_state=state)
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
    cmds = {"closed-loop": cmd_closed_loop, "start-after": cmd_start_after, "faults": cmd_faults, "sigstop": cmd_sigstop,
            "python-drive": cmd_python_drive, "clean-exit": cmd_clean_exit, "drive-limit": cmd_drive_limit,
            "lost-master": cmd_lost_master}
    run_commands(cmds, __doc__)


if __name__ == "__main__":
    main()
