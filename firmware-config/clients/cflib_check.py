#!/usr/bin/env python3
"""Connects Bitcraze's cflib (pip install cflib) to a simulated Crazyflie over UDP, as a
lab's own scripts would: the full connect (link source, protocol version, parameter and
log TOCs), one parameter read, and one log block at 10 Hz for a few seconds.

    python3 firmware-config/clients/cflib_check.py udp://127.0.0.1:19850 [LOG_VARIABLE ...]

LOG_VARIABLE defaults to pm.vbat and supervisor.info; names the drone's log TOC lacks
are reported and left out (the native firmware builds no power module, so it has no
pm.vbat). Exit 0 when the connect completed, the parameter was read and at least 10 log
samples arrived; prints what it saw either way.
"""
import sys
import time

import cflib.crtp
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie


def main():
    uri = sys.argv[1] if len(sys.argv) > 1 else "udp://127.0.0.1:19850"
    wanted = sys.argv[2:] or ["pm.vbat", "supervisor.info"]
    cflib.crtp.init_drivers()
    cf = Crazyflie(rw_cache=None)
    started = time.monotonic()
    with SyncCrazyflie(uri, cf=cf) as scf:
        connected_s = time.monotonic() - started
        params = scf.cf.param.toc.toc
        logs = scf.cf.log.toc.toc
        n_params = sum(len(g) for g in params.values())
        n_logs = sum(len(g) for g in logs.values())
        protocol = scf.cf.platform.get_protocol_version()
        print(f"connected in {connected_s:.2f} s: protocol {protocol}, "
              f"{n_params} parameters, {n_logs} log variables")
        estimator = scf.cf.param.get_value("stabilizer.estimator")
        print(f"stabilizer.estimator = {estimator}")
        present = []
        for name in wanted:
            group, var = name.split(".", 1)
            if var in logs.get(group, {}):
                present.append(name)
            else:
                print(f"{name}: not in the drone's log TOC")
        if not present:
            print("no log variable to stream")
            return 1
        conf = LogConfig(name="check", period_in_ms=100)
        for name in present:
            conf.add_variable(name, logs[name.split(".")[0]][name.split(".")[1]].ctype)
        samples = []
        conf.data_received_cb.add_callback(lambda ts, data, _: samples.append((ts, data)))
        scf.cf.log.add_config(conf)
        conf.start()
        time.sleep(3.0)
        conf.stop()
        print(f"{len(samples)} log samples in 3 s; last: {samples[-1][1] if samples else None}")
        ok = estimator is not None and len(samples) >= 10
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
