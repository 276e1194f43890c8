"""Fly one simulated Crazyflie with the real cflib over UDP and report what happened as JSON.

Usage: python cflib_flight.py udp://127.0.0.1:PORT

Run by crates/sim/tests/cflib_interop.rs; the Rust test makes the assertions. Every phase is
timed with time.monotonic() so the logged positions can be matched to the commands.
"""
import json
import sys
import threading
import time

import cflib.crtp
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.mem import MemoryElement, Poly4D
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

uri = sys.argv[1]
cflib.crtp.init_drivers()

report = {'events': [], 'samples': [], 'phases': []}
lock = threading.Lock()
t0 = time.monotonic()


def now():
    return time.monotonic() - t0


def event(name, **kw):
    with lock:
        report['events'].append(dict(name=name, t=now(), **kw))


def phase(name):
    report['phases'].append({'name': name, 't': now()})


cf = Crazyflie(rw_cache=None)
cf.connection_failed.add_callback(lambda u, msg: event('connection_failed', msg=str(msg)))
cf.connection_lost.add_callback(lambda u, msg: event('connection_lost', msg=str(msg)))
cf.disconnected.add_callback(lambda u: event('disconnected'))

with SyncCrazyflie(uri, cf=cf) as scf:
    phase('connected')
    report['protocol_version'] = cf.platform.get_protocol_version()
    report['log_toc'] = sorted(
        f'{g}.{n}' for g, items in cf.log.toc.toc.items() for n in items)
    report['param_toc'] = sorted(
        f'{g}.{n}' for g, items in cf.param.toc.toc.items() for n in items)

    # Read a parameter, write another and read it back.
    report['estimator'] = cf.param.get_value('stabilizer.estimator')
    done = threading.Event()
    cf.param.add_update_callback(
        group='locSrv', name='extPosStdDev', cb=lambda name, value: done.set())
    cf.param.set_value('locSrv.extPosStdDev', '0.005')
    report['write_confirmed'] = done.wait(5.0)
    report['ext_pos_std'] = cf.param.get_value('locSrv.extPosStdDev')

    # A log block at 20 Hz.
    lg = LogConfig(name='pos', period_in_ms=50)
    for v in ('stateEstimate.x', 'stateEstimate.y', 'stateEstimate.z', 'pm.vbat'):
        lg.add_variable(v, 'float')
    lg.add_variable('supervisor.info', 'uint16_t')

    def on_data(ts, data, conf):
        with lock:
            report['samples'].append({
                't': now(), 'ts': ts,
                'x': data['stateEstimate.x'], 'y': data['stateEstimate.y'],
                'z': data['stateEstimate.z'], 'vbat': data['pm.vbat'],
                'info': data['supervisor.info']})

    lg.data_received_cb.add_callback(on_data)
    cf.log.add_config(lg)
    lg.start()
    time.sleep(0.5)

    hl = cf.high_level_commander
    phase('takeoff')
    hl.takeoff(0.5, 1.5)
    time.sleep(2.5)

    phase('stream')
    end = time.monotonic() + 2.5
    while time.monotonic() < end:
        cf.commander.send_position_setpoint(0.6, -0.3, 0.7, 0.0)
        time.sleep(0.02)
    phase('stream_end')

    cf.commander.send_notify_setpoint_stop()

    # Upload a trajectory (one 2 s piece: y grows at 0.2 m/s) and fly it relative to here.
    mems = cf.mem.get_mems(MemoryElement.TYPE_TRAJ)
    report['traj_mems'] = len(mems)
    mems[0].trajectory = [Poly4D(2.0, y=Poly4D.Poly([0.0, 0.2, 0, 0, 0, 0, 0, 0]))]
    report['traj_upload'] = mems[0].write_data_sync()
    hl.define_trajectory(1, 0, 1)
    phase('trajectory')
    hl.start_trajectory(1, 1.0, relative_position=True)
    time.sleep(2.5)
    phase('trajectory_end')

    phase('land')
    hl.land(0.0, 2.0)
    time.sleep(3.0)
    phase('landed')
    lg.stop()
    time.sleep(0.2)

phase('closed')
report['link_open_after_close'] = cf.is_connected()
print(json.dumps(report))
