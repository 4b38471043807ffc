"""Smoke test of the independent CANopen stack (PyPI `canopen`) on a vcan interface.

A canopen.LocalNode (node 1, a minimal CiA 402-ish object dictionary built in code) and a
canopen.RemoteNode (the master) on two separate Networks (two sockets on the same interface):
expedited SDO upload and download in both directions, and the slave's heartbeat seen by the master.
"""

import argparse
import sys
import time


def build_od(canopen):
    from canopen import objectdictionary as odm

    od = canopen.ObjectDictionary()

    def var(name, index, dtype, access, default):
        v = odm.ODVariable(name, index, 0)
        v.data_type = dtype
        v.access_type = access
        v.default = default
        od.add_object(v)

    var("Device type", 0x1000, odm.UNSIGNED32, "ro", 0x00020192)  # CiA 402 servo
    var("Producer heartbeat time", 0x1017, odm.UNSIGNED16, "rw", 0)
    var("Controlword", 0x6040, odm.UNSIGNED16, "rw", 0)
    var("Statusword", 0x6041, odm.UNSIGNED16, "ro", 0x0250)
    var("Position actual value", 0x6064, odm.INTEGER32, "ro", -123456)
    var("Target torque", 0x6071, odm.INTEGER16, "rw", 0)
    var("Rated torque", 0x6076, odm.UNSIGNED32, "rw", 1500)
    return od


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--if", dest="ifname", default="vcan0")
    ap.add_argument("--timeout", type=float, default=2.0, help="SDO response timeout, seconds")
    a = ap.parse_args()

    t0 = time.monotonic()
    import canopen  # noqa: E402

    print(f"import canopen {canopen.__version__}: {time.monotonic() - t0:.2f}s")

    slave_net = canopen.Network()
    slave_net.connect(interface="socketcan", channel=a.ifname)
    master_net = canopen.Network()
    master_net.connect(interface="socketcan", channel=a.ifname)
    try:
        slave = canopen.LocalNode(1, build_od(canopen))
        slave_net.add_node(slave)
        master = canopen.RemoteNode(1, build_od(canopen))
        master_net.add_node(master)
        master.sdo.RESPONSE_TIMEOUT = a.timeout

        assert master.sdo[0x1000].raw == 0x00020192, "upload 0x1000"
        assert master.sdo[0x6064].raw == -123456, "upload 0x6064 (i32)"
        master.sdo[0x6071].raw = -321
        assert slave.sdo[0x6071].raw == -321, "download 0x6071 reached the slave"
        assert master.sdo[0x6071].raw == -321, "upload 0x6071 back"
        master.sdo[0x6040].raw = 0x000F
        assert slave.sdo[0x6040].raw == 0x000F, "download 0x6040"
        # raw bytes, as exod's own SDO client will do them
        master.sdo.download(0x6076, 0, (2500).to_bytes(4, "little"))
        assert master.sdo.upload(0x6076, 0) == (2500).to_bytes(4, "little"), "raw u32 round trip"
        # an abort: writing a read-only object
        try:
            master.sdo[0x6041].raw = 1
        except canopen.SdoAbortedError as e:
            print(f"expected abort: 0x{e.code:08X}")
        else:
            raise AssertionError("write to read-only 0x6041 was not aborted")

        slave.nmt.state = "PRE-OPERATIONAL"
        slave.nmt.start_heartbeat(100)
        state = master.nmt.wait_for_heartbeat(timeout=10 * a.timeout)
        print(f"heartbeat from node 1: {state}")
        slave.nmt.stop_heartbeat()
    finally:
        slave_net.disconnect()
        master_net.disconnect()
    print(f"OK: canopen {canopen.__version__} SDO + heartbeat on {a.ifname} ({time.monotonic() - t0:.2f}s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
