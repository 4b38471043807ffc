"""Raw AF_CAN round trip: N frames from a TX socket must all arrive at an RX socket, in order.

Python stdlib only (socket.AF_CAN). Frames alternate standard and extended ids, lengths 0..8, and
carry a sequence number so that loss, duplication and reordering are all detected. The RX socket
enables SO_RXQ_OVFL so a kernel-side drop is reported even if the sequence check would pass.

The sender keeps at most WINDOW frames in flight (sent, not yet read): the check is the bus's
delivery, not how long a reader may stall. Unpaced, 1000 frames go out in ~0.3 s, and a reader
stalled by a TCG guest on a loaded host overflowed its socket (the kernel caps SO_RCVBUF at
net.core.rmem_max: 12 frames dropped, seen in a full run).
"""

import argparse
import json
import socket
import struct
import sys
import threading
import time

CAN_EFF_FLAG = 0x80000000
SO_RXQ_OVFL = 40  # include/uapi/asm-generic/socket.h
FRAME = struct.Struct("=IB3x8s")  # struct can_frame
WINDOW = 64  # frames in flight: well inside the default receive buffer


def frame_for(i):
    if i % 2:
        can_id = (0x1000000 + i) | CAN_EFF_FLAG
    else:
        can_id = 0x100 + (i % 0x600)
    length = i % 9
    data = struct.pack("<I", i) + bytes([(i * 7 + k) & 0xFF for k in range(4)])
    return can_id, length, data[:length]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--if", dest="ifname", default="vcan0")
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds of RX silence before giving up")
    ap.add_argument("--json")
    a = ap.parse_args()

    rx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    rx.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    rx.bind((a.ifname,))
    rx.settimeout(a.timeout)
    tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    tx.bind((a.ifname,))

    received = []
    drops = [0]
    errors = []

    def reader():
        try:
            while len(received) < a.count:
                msg, anc, _flags, _addr = rx.recvmsg(FRAME.size, socket.CMSG_SPACE(4))
                for level, typ, cdata in anc:
                    if level == socket.SOL_SOCKET and typ == SO_RXQ_OVFL and len(cdata) >= 4:
                        drops[0] = struct.unpack("=I", cdata[:4])[0]
                can_id, length, data = FRAME.unpack(msg)
                received.append((can_id, length, data[:length]))
        except socket.timeout:
            errors.append(f"RX timeout after {len(received)} frames")
        except OSError as e:
            errors.append(f"RX error after {len(received)} frames: {e}")

    t = threading.Thread(target=reader)
    t.start()
    t0 = time.monotonic()
    sent = 0
    for i in range(a.count):
        while sent - len(received) >= WINDOW and t.is_alive():
            time.sleep(0.0005)
        can_id, length, data = frame_for(i)
        while True:
            try:
                tx.send(FRAME.pack(can_id, length, data.ljust(8, b"\0")))
                break
            except OSError as e:  # ENOBUFS: queue full, the frame was NOT sent; retry it
                if e.errno != 105:
                    raise
                time.sleep(0.001)
        sent += 1
    t_tx = time.monotonic() - t0
    t.join()
    t_all = time.monotonic() - t0

    problems = list(errors)
    for i, got in enumerate(received):
        want = frame_for(i)
        if got != want:
            problems.append(f"frame {i}: want {want!r} got {got!r}")
            break
    if len(received) != a.count:
        problems.append(f"received {len(received)} of {a.count}")
    if drops[0]:
        problems.append(f"kernel reports {drops[0]} dropped frames (SO_RXQ_OVFL)")

    report = {"sent": sent, "received": len(received), "kernel_drops": drops[0],
              "tx_seconds": round(t_tx, 4), "total_seconds": round(t_all, 4),
              "frames_per_second": round(len(received) / t_all, 1) if t_all else None,
              "problems": problems}
    print(json.dumps(report, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
