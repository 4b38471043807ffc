"""An independent CANopen rig for case 09: a CiA 402 drive (node 1) and a CiA 406 joint encoder
(node 2) made of PyPI `canopen` LocalNodes (their SDO servers and NMT slaves, heartbeats by
python-can's cyclic send), with a flexible-joint knee behind them. Nothing here comes from the
Rust side: the object dictionaries, the PDO mapping rules, the CiA 402 state machine and the
plant are written from the wire contract (docs/can.md) and CiA 402 alone.

The drive's own limits (CiA 402): the applied torque is clamped to +-0x6072 (per mille of the
rated torque, power-on 32767); its heartbeat consumer (0x1016:1) trips when the watched node's
heartbeat stops for the consumer time: EMCY 0x8130, then the abort connection option 0x6007
(1 fault, power-on; 2 Disable voltage; 3 quick stop); a quick stop ends as 0x605A says (0 at
once, 1..4 after --stop-ramp in Switch on disabled, 5..8 stays), a fault reaction lasts 0
(0x605E = 0) or --stop-ramp. The torque drops to zero at once in every one of them.

    canopen_drive.py --if vcan0 --ready FILE --summary FILE [--dt 0.001] [--stop-ramp 0.05]

Runs until SIGTERM. In lockstep: the knee advances --dt per SYNC.
"""

import argparse
import json
import math
import signal
import sys
import threading
import time

# joint side, as config/exod.toml's [plant] (no cable friction, no backlash)
J, B, K, M, G = 2.2e-3, 0.2, 114.59, 0.1088, 2.0 * 0.22 * 9.80665

STATUS = {"sod": 0x0250, "rtso": 0x0231, "so": 0x0233, "oe": 0x0237, "qsa": 0x0217, "fra": 0x021F, "fault": 0x0218}


def build_od(canopen, node_id, drive, rated):
    from canopen import objectdictionary as odm

    od = canopen.ObjectDictionary()

    def var(name, index, sub, dtype, access, default):
        v = odm.ODVariable(name, index, sub)
        v.data_type, v.access_type, v.default = dtype, access, default
        return v

    def plain(name, index, dtype, access, default):
        od.add_object(var(name, index, 0, dtype, access, default))

    def record(name, index, members):
        r = odm.ODRecord(name, index)
        for sub, dtype, access, default in members:
            r.add_member(var(f"{name} {sub}", index, sub, dtype, access, default))
        od.add_object(r)

    def pdo(comm, cob, mapping):
        record(f"comm {comm:#x}", comm, [(0, odm.UNSIGNED8, "ro", 2), (1, odm.UNSIGNED32, "rw", cob), (2, odm.UNSIGNED8, "rw", 255)])
        record(f"map {comm + 0x200:#x}", comm + 0x200,
               [(0, odm.UNSIGNED8, "rw", len(mapping))] + [(i, odm.UNSIGNED32, "rw", (mapping + [0] * 8)[i - 1]) for i in range(1, 9)])

    n = node_id
    plain("Device type", 0x1000, odm.UNSIGNED32, "const", 0x00020192 if drive else 0x00010196)
    plain("Error register", 0x1001, odm.UNSIGNED8, "ro", 0)
    plain("Producer heartbeat time", 0x1017, odm.UNSIGNED16, "rw", 0)
    if drive:
        record("Consumer heartbeat time", 0x1016, [(0, odm.UNSIGNED8, "ro", 1), (1, odm.UNSIGNED32, "rw", 0)])
        pdo(0x1400, 0x200 + n, [0x60400010])
        pdo(0x1401, 0x80000300 + n, [])
        pdo(0x1800, 0x40000180 + n, [0x60410010])
        pdo(0x1801, 0xC0000280 + n, [])
        plain("Controlword", 0x6040, odm.UNSIGNED16, "rw", 0)
        plain("Statusword", 0x6041, odm.UNSIGNED16, "ro", STATUS["sod"])
        plain("Modes of operation", 0x6060, odm.INTEGER8, "rw", 0)
        plain("Modes of operation display", 0x6061, odm.INTEGER8, "ro", 0)
        plain("Position actual value", 0x6064, odm.INTEGER32, "ro", 0)
        plain("Velocity actual value", 0x606C, odm.INTEGER32, "ro", 0)
        plain("Target torque", 0x6071, odm.INTEGER16, "rw", 0)
        plain("Max torque", 0x6072, odm.UNSIGNED16, "rw", 32767)
        plain("Abort connection option code", 0x6007, odm.INTEGER16, "rw", 1)
        plain("Quick stop option code", 0x605A, odm.INTEGER16, "rw", 2)
        plain("Fault reaction option code", 0x605E, odm.INTEGER16, "rw", 0)
        plain("Motor rated torque", 0x6076, odm.UNSIGNED32, "ro", rated)
        plain("Torque actual value", 0x6077, odm.INTEGER16, "ro", 0)
    else:
        pdo(0x1800, 0x40000180 + n, [0x60040020])
        pdo(0x1801, 0xC0000280 + n, [])
        plain("Position value", 0x6004, odm.UNSIGNED32, "ro", 0)
    return od


class Rig:
    def __init__(self, canopen, net, a):
        from canopen.sdo import SdoAbortedError

        self.Abort = SdoAbortedError
        self.a = a
        self.net = net
        self.lock = threading.RLock()
        self.drive = canopen.LocalNode(1, build_od(canopen, 1, True, a.rated))
        self.encoder = canopen.LocalNode(2, build_od(canopen, 2, False, a.rated))
        self.nodes = [self.drive, self.encoder]
        self.mappable = {0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6077, 0x6004}
        for node in self.nodes:
            net.add_node(node)
            node.add_write_callback(self.make_on_write(node))
        net.subscribe(0x000, self.on_nmt)
        net.subscribe(0x080, self.on_sync)
        net.subscribe(0x201, self.on_rpdo)
        self.state = "sod"
        self.prev_cw = 0
        self.x = [0.0, 0.0, 0.0, 0.0]  # q, dq, theta, dtheta
        self.applied = 0
        self.syncs = {1: 0, 2: 0}
        self.n_syncs = 0
        self.rpdos = 0
        self.enable_entries = 0
        self.quick_stops = 0
        self.faults = 0
        self.max_torque = 0
        self.stop_until = None  # when a quick stop or a fault reaction ends
        self.consumer = None  # (watched node, time s), armed by its first heartbeat
        self.last_hb = None
        self.events = []
        self.n = a.gear * a.pulley
        self.update_objects()
        for node in self.nodes:
            self.boot(node)

    # ---- helpers -----------------------------------------------------------------------------
    def get(self, node, index, sub=0, signed=False):
        return int.from_bytes(node.get_data(index, sub), "little", signed=signed)

    def put(self, node, index, value, sub=0, size=None, signed=False):
        obj = node._find_object(index, sub)
        size = size or len(obj) // 8
        node.set_data(index, sub, int(value).to_bytes(size, "little", signed=signed))

    def log(self, text):
        self.events.append(f"{time.monotonic():.4f} {text}")

    def boot(self, node):
        for index in [i for i in node.data_store if 0x1000 <= i <= 0x1FFF]:
            del node.data_store[index]
        node.nmt.state = "INITIALISING"  # sends the boot-up
        node.nmt.state = "PRE-OPERATIONAL"
        self.log(f"node {node.id}: boot-up")

    def pdo_valid(self, node, comm):
        return not self.get(node, comm, 1) & 0x80000000

    # ---- SDO write rules (CiA 301 PDO configuration, CiA 402 mode) -----------------------------
    def make_on_write(self, node):
        def on_write(index, subindex, od, data, **_):
            value = int.from_bytes(data, "little")
            if 0x1400 <= index <= 0x1BFF:
                is_map = 0x1600 <= index < 0x1800 or index >= 0x1A00
                comm = index - 0x200 if is_map else index
                if is_map:
                    if self.pdo_valid(node, comm):
                        raise self.Abort(0x08000022)
                    if subindex == 0:
                        bits = 0
                        for i in range(1, value + 1):
                            e = self.get(node, index, i)
                            if e >> 16 not in self.mappable:
                                raise self.Abort(0x06040041)
                            bits += e & 0xFF
                        if value > 8 or bits > 64:
                            raise self.Abort(0x06040042)
                    elif self.get(node, index, 0) != 0:
                        raise self.Abort(0x08000022)
                    elif value and value >> 16 not in self.mappable:
                        raise self.Abort(0x06040041)
                elif subindex == 1:
                    cur = self.get(node, index, 1)
                    if not cur & 0x80000000 and not value & 0x80000000 and (cur ^ value) & 0x7FF:
                        raise self.Abort(0x06090030)
            if node is self.drive and index == 0x6060:
                mode = int.from_bytes(data, "little", signed=True)
                if mode not in (0, 8, 9, 10):
                    raise self.Abort(0x06090030)
                self.put(node, 0x6061, mode, signed=True)
            if node is self.drive and index == 0x6040:
                with self.lock:
                    self.controlword(value)
            if node is self.drive and index == 0x1016 and subindex == 1:
                with self.lock:
                    watched, ms = value >> 16 & 0x7F, value & 0xFFFF
                    self.consumer, self.last_hb = ((watched, ms / 1000.0) if ms else None), None
                    if ms:
                        self.net.subscribe(0x700 + watched, self.on_watched_heartbeat)
        return on_write

    # ---- NMT ---------------------------------------------------------------------------------
    def on_nmt(self, can_id, data, timestamp):
        cmd, target = data[0], data[1]
        for node in self.nodes:
            if target in (0, node.id) and cmd in (0x81, 0x82):
                if cmd == 0x81:
                    with self.lock:
                        self.set_state("sod")
                if node is self.drive:
                    with self.lock:
                        self.consumer, self.last_hb = None, None
                self.boot(node)
            elif target in (0, node.id):
                self.log(f"node {node.id}: NMT {cmd:#x} -> {node.nmt.state}")

    # ---- CiA 402 -----------------------------------------------------------------------------
    def set_state(self, s):
        if s != self.state:
            self.log(f"drive: {self.state} -> {s}")
            if s == "oe":
                self.enable_entries += 1
            else:
                self.applied = 0
            self.state = s
            self.put(self.drive, 0x6041, STATUS[s])
            option = lambda index: self.get(self.drive, index, signed=True)  # noqa: E731
            if s == "qsa":
                self.quick_stops += 1
                qs = option(0x605A)
                self.stop_until = time.monotonic() + (0 if qs == 0 else self.a.stop_ramp) if qs <= 4 else None
            elif s == "fra":
                self.faults += 1
                self.stop_until = time.monotonic() + (0 if option(0x605E) == 0 else self.a.stop_ramp)
            else:
                self.stop_until = None

    def tick(self):
        """Time passes: the end of a quick stop or a fault reaction, the heartbeat consumer."""
        with self.lock:
            now = time.monotonic()
            if self.stop_until is not None and now >= self.stop_until:
                self.set_state("sod" if self.state == "qsa" else "fault")
            if self.consumer and self.last_hb is not None and now - self.last_hb > self.consumer[1]:
                self.log(f"drive: heartbeat of node {self.consumer[0]} lost (consumer {self.consumer[1]} s)")
                self.last_hb = None  # tripped: re-armed by the next heartbeat
                self.net.send_message(0x080 + self.drive.id, (0x8130).to_bytes(2, "little") + bytes([0x11, 0, 0, 0, 0, 0]))
                option = self.get(self.drive, 0x6007, signed=True)
                self.log(f"drive: abort connection option 0x6007 = {option}")
                if self.state in ("fault", "fra"):
                    pass
                elif option == 1:
                    self.set_state("fra")
                elif option == 2:
                    self.set_state("sod")
                elif option == 3 and self.state == "oe":
                    self.set_state("qsa")
                elif option == 3 and self.state in ("rtso", "so"):
                    self.set_state("sod")

    def on_watched_heartbeat(self, can_id, data, timestamp):
        with self.lock:
            if self.consumer and can_id == 0x700 + self.consumer[0]:
                self.last_hb = time.monotonic()

    def controlword(self, cw):
        edge = cw & 0x80 and not self.prev_cw & 0x80
        self.prev_cw = cw
        s = self.state
        if s == "fault":
            if edge:
                self.set_state("sod")
            return
        if s == "fra":
            return
        if cw & 0x80:
            return
        if not cw & 0x02:
            return self.set_state("sod")
        if s == "qsa":
            return self.set_state("oe") if cw & 0x0F == 0x0F else None
        if cw & 0x06 == 0x02:
            return self.set_state("qsa" if s == "oe" else "sod")
        if cw & 0x07 == 0x06:
            return self.set_state("rtso")
        if cw & 0x0F == 0x07 and s in ("rtso", "so", "oe"):
            return self.set_state("so")
        if cw & 0x0F == 0x0F and s in ("rtso", "so", "oe"):
            return self.set_state("oe")

    # ---- PDOs --------------------------------------------------------------------------------
    def on_rpdo(self, can_id, data, timestamp):
        d = self.drive
        if d.nmt.state != "OPERATIONAL" or not self.pdo_valid(d, 0x1400) or self.get(d, 0x1400, 1) & 0x7FF != can_id:
            return
        entries = [self.get(d, 0x1600, i) for i in range(1, self.get(d, 0x1600, 0) + 1)]
        if sum(e & 0xFF for e in entries) // 8 != len(data):
            return
        with self.lock:
            self.rpdos += 1
            at = 0
            for e in entries:
                size = (e & 0xFF) // 8
                # (a write of 0x6040 runs the state machine through the write callback)
                d.set_data(e >> 16, (e >> 8) & 0xFF, bytes(data[at:at + size]))
                at += size

    def tpdos(self, node):
        frames = []
        for comm in (0x1800, 0x1801):
            if not self.pdo_valid(node, comm):
                continue
            t = self.get(node, comm, 2)
            if not 1 <= t <= 240 or self.syncs[node.id] % t:
                continue
            payload = b""
            for i in range(1, self.get(node, comm + 0x200, 0) + 1):
                e = self.get(node, comm + 0x200, i)
                payload += node.get_data(e >> 16, (e >> 8) & 0xFF)[: (e & 0xFF) // 8]
            frames.append((self.get(node, comm, 1) & 0x7FF, payload))
        return frames

    # ---- the knee ----------------------------------------------------------------------------
    def deriv(self, x, tau):
        q, dq, th, dth = x
        spring = K * (th - q)
        return [dq, (spring - G * math.sin(q)) / M, dth, (tau - B * dth - spring) / J]

    def advance(self, tau, dt, n=5):
        h = dt / n
        for _ in range(n):
            x = self.x
            k1 = self.deriv(x, tau)
            k2 = self.deriv([a + 0.5 * h * b for a, b in zip(x, k1)], tau)
            k3 = self.deriv([a + 0.5 * h * b for a, b in zip(x, k2)], tau)
            k4 = self.deriv([a + h * b for a, b in zip(x, k3)], tau)
            self.x = [a + h / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]

    def update_objects(self):
        a = self.a
        q, _, th, dth = self.x
        per_rad = a.increments * self.n / (2 * math.pi)
        self.put(self.drive, 0x6064, round(th * per_rad) + a.motor_offset, signed=True)
        self.put(self.drive, 0x606C, round(dth * per_rad), signed=True)
        self.put(self.drive, 0x6077, self.applied, signed=True)
        counts = (round(q / (2 * math.pi) * a.encoder_counts) + a.encoder_offset) % a.encoder_counts
        self.put(self.encoder, 0x6004, counts)

    def on_sync(self, can_id, data, timestamp):
        with self.lock:
            self.n_syncs += 1
            pm = self.applied if self.state == "oe" else 0
            tau = pm / 1000.0 * self.a.rated / 1000.0 * self.n
            self.advance(tau, self.a.dt)
            self.update_objects()
            out = []
            for node in self.nodes:
                if node.nmt.state == "OPERATIONAL":
                    self.syncs[node.id] += 1
                    out += self.tpdos(node)
            mode = self.get(self.drive, 0x6061, signed=True)
            target = self.get(self.drive, 0x6071, signed=True)
            limit = min(self.get(self.drive, 0x6072), 32767)
            self.applied = max(-limit, min(limit, target)) if self.state == "oe" and mode == 10 else 0
            self.max_torque = max(self.max_torque, abs(self.applied))
        for cob, payload in out:
            self.net.send_message(cob, payload)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--if", dest="ifname", default="vcan0")
    ap.add_argument("--ready")
    ap.add_argument("--summary")
    ap.add_argument("--dt", type=float, default=0.001)
    ap.add_argument("--rated", type=int, default=250)
    ap.add_argument("--increments", type=int, default=4096)
    ap.add_argument("--gear", type=float, default=30.0)
    ap.add_argument("--pulley", type=float, default=1.0)
    ap.add_argument("--encoder-counts", type=int, default=131072)
    ap.add_argument("--encoder-offset", type=int, default=1000)
    ap.add_argument("--motor-offset", type=int, default=-777)
    ap.add_argument("--stop-ramp", type=float, default=0.05)
    a = ap.parse_args()

    t0 = time.monotonic()
    import canopen

    # The handlers only set a flag: a threading.Event's set() takes the lock its wait() holds in
    # this same (main) thread, so a SIGTERM landing inside wait() deadlocked the drive for good
    # (CI: case 18 hung 1800 s in py_stop; 1 of 200 SIGTERMs on a plain loop here).
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    signal.signal(signal.SIGINT, lambda *_: stopping.append(True))
    net = canopen.Network()
    net.connect(interface="socketcan", channel=a.ifname)
    try:
        rig = Rig(canopen, net, a)
        print(f"canopen {canopen.__version__}: drive node 1, encoder node 2 on {a.ifname} ({time.monotonic() - t0:.1f} s)", flush=True)
        if a.ready:
            open(a.ready, "w").close()
        while not stopping:
            time.sleep(0.005)
            rig.tick()
    finally:
        for node in (rig.drive, rig.encoder) if "rig" in dir() else ():
            node.nmt.stop_heartbeat()
        net.disconnect()
    summary = {"syncs": rig.n_syncs, "rpdos": rig.rpdos, "enable_entries": rig.enable_entries,
               "quick_stops": rig.quick_stops, "faults": rig.faults,
               "max_abs_torque_per_mille": rig.max_torque, "final_state": rig.state,
               "nmt_states": {n.id: n.nmt.state for n in (rig.drive, rig.encoder)},
               "q_deg": math.degrees(rig.x[0]), "events": rig.events}
    print(json.dumps({k: v for k, v in summary.items() if k != "events"}), flush=True)
    if a.summary:
        with open(a.summary, "w") as f:
            json.dump(summary, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
