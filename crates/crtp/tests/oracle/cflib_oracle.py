#!/usr/bin/env python3
"""Byte oracle for the CRTP encoders: runs the real cflib (0.1.34) and reports what it sends.

Reads one JSON request per line on stdin and answers one JSON line on stdout, in order:

    {"proto": 12, "call": "commander.send_setpoint", "args": [1.0, 2.0, 3.0, 40000]}
    -> {"packets": [[60, "0000803f..."]], "ret": null, "error": null}

`call` is `<object>.<method>` on a fresh stub Crazyflie whose `platform` (a real
PlatformService) reports `proto` as the protocol version. Objects: commander, hl, localization,
supervisor, platform, param (real cflib classes), encoding (cflib.utils.encoding functions).
`kwargs` is optional. "platform_version_request" feeds the platform service a link-source
reply naming a Crazyflie, to which cflib answers with the protocol version request.
"param_toc" calls `method` ("set_value", "request_param_update" or "get_default_value") with
`args` on a connected
Param holding a fake TOC (`toc` as for "log"). "toc_fetch" runs cflib's TocFetcher on `port`
(2 or 5), feeding it the channel-0 `replies` (hex payloads) in order; "ret" is 1 once it has
finished. "log" drives a real LogConfig against a fake TOC:

    {"proto": 12, "call": "log", "toc": [[id, type, "group", "name"], ...],
     "vars": [["group.name", "float" or null], ...], "period_ms": 100,
     "ops": ["create", "start", "stop", "delete"]}

Each packet is [header byte, payload hex]; "ret" is the call's return value when it is an int.
A cflib exception becomes {"error": "..."} and the loop goes on. Nothing here encodes a packet
itself: every byte comes from cflib.
"""

import contextlib
import io
import json
import logging
import sys
import warnings

from cflib.crazyflie.commander import Commander
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crazyflie.localization import Localization
from cflib.crazyflie.log import Log, LogConfig, LogTocElement
from cflib.crazyflie.param import Param, ParamTocElement, _ParamUpdater
from cflib.crazyflie.platformservice import PlatformService
from cflib.crazyflie.supervisor import Supervisor
from cflib.crazyflie.toc import Toc, TocFetcher
from cflib.crtp.crtpstack import CRTPPacket, CRTPPort
from cflib.utils import encoding
from cflib.utils.callbacks import Caller


class StubCrazyflie:
    """Just enough of cflib's Crazyflie for the subsystems: records every packet sent."""

    def __init__(self, proto):
        self.sent = []
        self.link = object()  # LogConfig only talks when a link exists
        self.disconnected = Caller()
        self.connection_requested = Caller()
        self.platform = PlatformService(self)
        self.platform._protocolVersion = proto
        self.supervisor = Supervisor(self)
        self.log = Log(self)

    def add_port_callback(self, port, cb):
        pass

    def remove_port_callback(self, port, cb):
        pass

    def send_packet(self, pk, expected_reply=(), resend=False, timeout=0.2):
        self.sent.append([pk.get_header(), bytes(pk.data).hex()])


def run_log(cf, req):
    cf.log.refresh_toc(lambda: None, None)  # sets useV2 from the protocol version
    toc = Toc()
    for ident, type_byte, group, name in req['toc']:
        data = bytes([type_byte]) + group.encode() + b'\0' + name.encode() + b'\0'
        toc.add_element(LogTocElement(ident, data))
    cf.log.toc = toc
    cf.sent.clear()  # drop the reset packet refresh_toc sent
    conf = LogConfig('oracle', req['period_ms'])
    for name, fetch_as in req['vars']:
        conf.add_variable(name, fetch_as)
    cf.log.add_config(conf)
    for op in req['ops']:
        if op == 'start':
            conf.added = True  # as after the CREATE reply: start sends START, not CREATE
        getattr(conf, op)()
    return conf.id


def run_param(cf, req):
    # A connected Param with a fake TOC. Its updater thread is never started: the packets
    # cflib queues for it (built by cflib, sent unchanged by the thread) are recorded instead.
    param = Param(cf)
    param._useV2 = req['proto'] >= 4
    toc = Toc()
    for ident, type_byte, group, name in req['toc']:
        data = bytes([type_byte]) + group.encode() + b'\0' + name.encode() + b'\0'
        toc.add_element(ParamTocElement(ident, data))
    param.toc = toc
    param.param_updater = _ParamUpdater(cf, param._useV2, lambda pk: None)
    param._initialized.set()
    args = list(req['args'])
    if req['method'] == 'get_default_value':
        args.append(lambda name, value: None)  # the answer callback; no answer comes
    getattr(param, req['method'])(*args)
    queue = param.param_updater.request_queue
    while not queue.empty():
        pk = queue.get()
        cf.sent.append([pk.get_header(), bytes(pk.data).hex()])


class NoCache:
    def fetch(self, crc):
        return None

    def insert(self, crc, toc):
        pass


def run_toc_fetch(cf, req):
    # cflib's TOC download, fed the given channel-0 replies (hex payloads) one after another.
    element = LogTocElement if req['port'] == 5 else ParamTocElement
    done = []
    fetcher = TocFetcher(cf, element, req['port'], Toc(), lambda: done.append(1), NoCache())
    fetcher.start()
    for data in req['replies']:
        pk = CRTPPacket()
        pk.set_header(req['port'], 0)
        pk.data = bytes.fromhex(data)
        fetcher._new_packet_cb(pk)
    return len(done)


def handle(req):
    cf = StubCrazyflie(req.get('proto', 12))
    call = req['call']
    if call == 'log':
        ret = run_log(cf, req)
    elif call == 'toc_fetch':
        ret = run_toc_fetch(cf, req)
    elif call == 'param_toc':
        ret = run_param(cf, req)
    elif call == 'platform_version_request':
        # The link-source reply a Crazyflie gives; cflib answers it with the version request.
        pk = CRTPPacket()
        pk.set_header(CRTPPort.LINKCTRL, 1)
        pk.data = b'Bitcraze Crazyflie'.ljust(30, b'\0')
        cf.platform._crt_service_callback(pk)
        ret = None
    else:
        obj_name, method = call.split('.', 1)
        objs = {
            'commander': lambda: Commander(cf),
            'hl': lambda: HighLevelCommander(cf),
            'localization': lambda: Localization(cf),
            'supervisor': lambda: cf.supervisor,
            'platform': lambda: cf.platform,
            'param': lambda: Param(cf),
            'encoding': lambda: encoding,
        }
        fn = getattr(objs[obj_name](), method)
        ret = fn(*req.get('args', []), **req.get('kwargs', {}))
    if isinstance(ret, bool) or not isinstance(ret, int):
        ret = None
    return {'packets': cf.sent, 'ret': ret, 'error': None}


def main():
    warnings.simplefilter('ignore')  # cflib's deprecation notices
    logging.disable(logging.CRITICAL)  # e.g. the unanswered supervisor bitfield request
    out = sys.stdout
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            # cflib prints warnings (e.g. spiral saturation) to stdout: keep them off the answers.
            with contextlib.redirect_stdout(io.StringIO()):
                answer = handle(json.loads(line))
        except Exception as e:  # noqa: BLE001 - every cflib refusal is an answer
            answer = {'packets': [], 'ret': None, 'error': f'{type(e).__name__}: {e}'}
        out.write(json.dumps(answer) + '\n')
        out.flush()


if __name__ == '__main__':
    main()
