//! Differential tests: every encoder against the real cflib 0.1.34, run as a byte oracle.
//!
//! Each test generates a few hundred seeded random argument sets per cflib call (realistic
//! ranges plus edge values: ±0, subnormals, range limits), for every protocol version cflib
//! gates on (7, 8, 9, 10, 12), encodes them here and sends the same calls in one batch to
//! `tests/oracle/cflib_oracle.py`, which runs cflib's own classes with a stub Crazyflie and
//! reports header and payload bytes. One Python process per test.
//!
//! Floats cross the boundary exactly: an `f32` argument is printed as the decimal of its
//! `f64` widening (Rust's shortest round-trip form), which Python parses to the same double,
//! so cflib's `struct.pack('<f', …)` sees the very value we encode.
//!
//! Needs `target/venv` with cflib (`.ci/install-cflib`). Without it the tests print SKIP and
//! pass, except under `CI`, where a missing oracle fails.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Command as Process, Stdio};
use std::sync::OnceLock;

use serde_json::Value as Json;
use streamline_core::Timestamp;
use streamline_crtp::hl::{HlCommand, TrajectoryType};
use streamline_crtp::link_service::SourceRequest;
use streamline_crtp::localization::{ExternalPose, ExternalPosition, LocalizationGeneric};
use streamline_crtp::log::{
    CMD_RESET, LogClientConfig, LogControl, LogControlReply, LogOp, LogOps, LogType,
};
use streamline_crtp::param::{
    ParamClientConfig, ParamError, ParamKind, ParamMisc, ParamValue, SetByName,
};
use streamline_crtp::platform::{PlatformCommand, VersionRequest};
use streamline_crtp::rpyt::RpytSetpoint;
use streamline_crtp::setpoint::{FullState, GenericSetpoint, NotifySetpointsStop};
use streamline_crtp::supervisor::{SafetyCommand, SupervisorQuery};
use streamline_crtp::toc::{
    LogLimits, NoTocCache, Toc, TocCache, TocFetcher, TocFetcherConfig, TocInfo, TocItem, TocReply,
};
use streamline_crtp::{
    Command, LogBlockSpec, LogClient, MemoryTocCache, Packet, ParamClient, port, quat,
};

/// Every protocol version at which cflib 0.1.34 changes what it sends (§7 of the protocol
/// reference): < 8 GO_TO and no spiral, ≤ 8 legacy yaw-rate setpoints, < 10 START_TRAJECTORY,
/// < 12 platform/localization safety fallbacks.
const PROTOS: [u8; 5] = [7, 8, 9, 10, 12];

/// Random cases per call and protocol version.
const CASES: usize = 200;

// ---------------------------------------------------------------------------------------------
// Oracle process

/// The venv's Python if it imports cflib (checked once per test binary).
fn python() -> Option<PathBuf> {
    static FOUND: OnceLock<bool> = OnceLock::new();
    let py = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/venv/bin/python");
    let ok = *FOUND.get_or_init(|| {
        py.exists()
            && Process::new(&py)
                .args(["-c", "import cflib.crazyflie.commander"])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success())
    });
    if ok {
        return Some(py);
    }
    let msg = format!(
        "no cflib venv at {} (install: .ci/install-cflib, i.e. python3 -m venv target/venv && \
         target/venv/bin/pip install cflib==0.1.34)",
        py.display()
    );
    assert!(
        std::env::var_os("CI").is_none(),
        "CI must run the cflib oracle: {msg}"
    );
    eprintln!("SKIP cflib oracle: {msg}");
    None
}

/// What cflib answered for one request.
#[derive(Debug)]
struct Answer {
    packets: Vec<(u8, Vec<u8>)>,
    ret: Option<u64>,
    error: Option<String>,
}

fn parse_answer(line: &str) -> Answer {
    let v: Json =
        serde_json::from_str(line).unwrap_or_else(|e| panic!("oracle said {line:?}: {e}"));
    let packets = v["packets"]
        .as_array()
        .expect("packets array")
        .iter()
        .map(|p| {
            let header = p[0].as_u64().expect("header") as u8;
            (header, unhex(p[1].as_str().expect("hex")))
        })
        .collect();
    Answer {
        packets,
        ret: v["ret"].as_u64(),
        error: v["error"].as_str().map(str::to_owned),
    }
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex digit"))
        .collect()
}

/// Run every request through one cflib process; `None` when the oracle is unavailable.
fn ask(requests: &[String]) -> Option<Vec<Answer>> {
    let py = python()?;
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/oracle/cflib_oracle.py");
    let mut child = Process::new(py)
        .arg(script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start the cflib oracle");
    let mut stdin = child.stdin.take().expect("stdin");
    let input: String = requests.iter().map(|r| format!("{r}\n")).collect();
    // Write from a thread: the answers fill the stdout pipe while we are still writing.
    let writer = std::thread::spawn(move || {
        stdin.write_all(input.as_bytes()).expect("write requests");
    });
    let stdout = BufReader::new(child.stdout.take().expect("stdout"));
    let answers: Vec<Answer> = stdout
        .lines()
        .map(|l| parse_answer(&l.expect("read answer")))
        .collect();
    writer.join().expect("writer thread");
    assert!(
        child.wait().expect("oracle exit").success(),
        "oracle failed"
    );
    assert_eq!(answers.len(), requests.len(), "one answer per request");
    Some(answers)
}

// ---------------------------------------------------------------------------------------------
// Cases

/// What our side produced for a case.
enum Expect {
    /// These packets, in order (possibly none: cflib sends nothing either).
    Packets(Vec<Packet>),
    /// cflib's call returns this integer (quaternion compression).
    Ret(u64),
    /// Ours refused the call; cflib must raise.
    Refused,
}

struct Case {
    request: String,
    expect: Expect,
}

#[derive(Default)]
struct Cases(Vec<Case>);

impl Cases {
    fn packets(&mut self, request: String, packets: Vec<Packet>) {
        self.0.push(Case {
            request,
            expect: Expect::Packets(packets),
        });
    }

    fn one(&mut self, request: String, packet: Packet) {
        self.packets(request, vec![packet]);
    }

    fn refused(&mut self, request: String) {
        self.0.push(Case {
            request,
            expect: Expect::Refused,
        });
    }

    fn ret(&mut self, request: String, ret: u64) {
        self.0.push(Case {
            request,
            expect: Expect::Ret(ret),
        });
    }

    /// Run all cases through the oracle and fail listing every mismatch.
    fn check(self, min_cases: usize) {
        assert!(
            self.0.len() >= min_cases,
            "only {} cases generated",
            self.0.len()
        );
        let requests: Vec<String> = self.0.iter().map(|c| c.request.clone()).collect();
        let Some(answers) = ask(&requests) else {
            return;
        };
        let mut bad = Vec::new();
        for (case, answer) in self.0.iter().zip(&answers) {
            match (&answer.error, &case.expect) {
                (Some(_), Expect::Refused) => continue,
                (None, Expect::Refused) => {
                    bad.push(format!(
                        "{}\n    ours refused, cflib sent {}",
                        case.request,
                        show(&answer.packets)
                    ));
                    continue;
                }
                (Some(e), _) => {
                    bad.push(format!("{}\n    cflib raised {e}", case.request));
                    continue;
                }
                (None, _) => {}
            }
            match &case.expect {
                Expect::Refused => {}
                Expect::Packets(ours) => {
                    let ours: Vec<(u8, Vec<u8>)> = ours
                        .iter()
                        .map(|p| (p.header().byte(), p.data().to_vec()))
                        .collect();
                    if ours != answer.packets {
                        bad.push(format!(
                            "{}\n    ours  {}\n    cflib {}",
                            case.request,
                            show(&ours),
                            show(&answer.packets)
                        ));
                    }
                }
                Expect::Ret(ours) => {
                    if answer.ret != Some(*ours) {
                        bad.push(format!(
                            "{}\n    ours  {ours:#010x}\n    cflib {:?}",
                            case.request,
                            answer.ret.map(|r| format!("{r:#010x}"))
                        ));
                    }
                }
            }
        }
        assert!(
            bad.is_empty(),
            "{} of {} cases differ from cflib; first ones:\n{}",
            bad.len(),
            self.0.len(),
            bad.iter().take(15).cloned().collect::<Vec<_>>().join("\n")
        );
    }
}

fn show(packets: &[(u8, Vec<u8>)]) -> String {
    packets
        .iter()
        .map(|(h, d)| {
            let hex: String = d.iter().map(|b| format!("{b:02x}")).collect();
            format!("[{h:02X}] {hex}")
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// A JSON request line. `args` and `kwargs` values are JSON fragments.
fn call(proto: u8, name: &str, args: &[String], kwargs: &[(&str, String)]) -> String {
    let kw: Vec<String> = kwargs.iter().map(|(k, v)| format!("\"{k}\":{v}")).collect();
    format!(
        "{{\"proto\":{proto},\"call\":\"{name}\",\"args\":[{}],\"kwargs\":{{{}}}}}",
        args.join(","),
        kw.join(",")
    )
}

/// An `f32` as the exact decimal of its `f64` widening.
fn f(v: f32) -> String {
    format!("{:?}", f64::from(v))
}

fn fs(v: &[f32]) -> String {
    format!(
        "[{}]",
        v.iter().map(|&x| f(x)).collect::<Vec<_>>().join(",")
    )
}

fn b(v: bool) -> String {
    v.to_string()
}

fn n(v: impl std::fmt::Display) -> String {
    v.to_string()
}

// ---------------------------------------------------------------------------------------------
// Seeded generator (deterministic, so a failure reproduces; no shrinking needed for bytes)

struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Rng {
        Rng(seed)
    }

    /// splitmix64
    fn u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn unit(&mut self) -> f64 {
        (self.u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn below(&mut self, n: u64) -> u64 {
        self.u64() % n
    }

    fn bool(&mut self) -> bool {
        self.u64() & 1 == 1
    }

    fn u8(&mut self) -> u8 {
        self.u64() as u8
    }

    /// An `f32` in `[-bound, bound]`: mostly uniform, sometimes an edge value (±0, ±tiny,
    /// subnormal, ±bound, simple numbers).
    fn f32_sym(&mut self, bound: f32) -> f32 {
        self.f32_in(-bound, bound)
    }

    /// An `f32` in `[lo, hi]`, with edge values in range.
    fn f32_in(&mut self, lo: f32, hi: f32) -> f32 {
        if self.below(5) == 0 {
            let edges = [
                0.0,
                -0.0,
                f32::from_bits(1),
                -f32::from_bits(1),
                f32::MIN_POSITIVE,
                1e-30,
                -1e-7,
                1.0,
                -1.0,
                0.5,
                lo,
                hi,
                hi * 0.999_999,
                lo * 0.999_999,
            ];
            let v = edges[self.below(edges.len() as u64) as usize];
            if v >= lo && v <= hi {
                return v;
            }
        }
        let v = (f64::from(lo) + self.unit() * (f64::from(hi) - f64::from(lo))) as f32;
        v.clamp(lo, hi)
    }

    /// Any finite `f32` (random bits; about half of them huge or tiny).
    fn f32_any(&mut self) -> f32 {
        loop {
            let v = f32::from_bits(self.u64() as u32);
            if v.is_finite() {
                return v;
            }
        }
    }

    /// A float argument for a raw `f32` field: usually realistic, sometimes any finite f32.
    fn f32_field(&mut self, bound: f32) -> f32 {
        if self.below(10) == 0 {
            self.f32_any()
        } else {
            self.f32_sym(bound)
        }
    }

    /// A unit quaternion `[x, y, z, w]` in `f32`, or one of the special orientations.
    fn quat(&mut self) -> [f32; 4] {
        if self.below(4) == 0 {
            let h = std::f32::consts::FRAC_1_SQRT_2;
            let specials = [
                [0.0, 0.0, 0.0, 1.0],
                [0.0, 0.0, 0.0, -1.0],
                [1.0, 0.0, 0.0, 0.0],
                [0.0, -1.0, 0.0, 0.0],
                [0.0, 0.0, h, h],
                [-0.0, 0.0, -h, h],
                [0.5, 0.5, 0.5, 0.5],
                [-0.5, 0.5, -0.5, 0.5],
                [0.1, -0.2, 0.3, -0.927],
                [-0.0, -0.0, -0.0, 1.0],
            ];
            return specials[self.below(specials.len() as u64) as usize];
        }
        let g: [f64; 4] = std::array::from_fn(|_| self.unit() * 2.0 - 1.0);
        let norm = g.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-9);
        g.map(|x| (x / norm) as f32)
    }
}

/// Is `q` one where cflib's double arithmetic (normalise with numpy, then scale) and the
/// firmware's single-precision arithmetic (which we follow) may legitimately round a 9-bit
/// magnitude differently, or pick a different largest component? Only such inputs are left
/// out of the quaternion comparison; they are rare and counted.
fn quat_near_rounding_edge(q: [f32; 4]) -> bool {
    let d = q.map(f64::from);
    let norm = d.iter().map(|x| x * x).sum::<f64>().sqrt();
    let a = d.map(|x| (x / norm).abs());
    let mut sorted = a;
    sorted.sort_by(f64::total_cmp);
    if sorted[3] - sorted[2] < 1e-5 && sorted[3] != sorted[2] {
        return true;
    }
    a.iter().any(|&x| {
        // The magnitude is floor(t): only a t next to a whole number can round either way.
        // (x = 0 gives t = 0.5 exactly on both sides.)
        let t = 511.0 * x * std::f64::consts::SQRT_2 + 0.5;
        (t - t.round()).abs() < 2e-4
    })
}

// ---------------------------------------------------------------------------------------------
// Port 3 and port 7: the Commander

#[test]
fn commander_matches_cflib() {
    let mut rng = Rng::new(0xC0FF_EE01);
    let mut cases = Cases::default();
    for proto in PROTOS {
        cases.one(
            call(proto, "commander.send_stop_setpoint", &[], &[]),
            GenericSetpoint::stop().encode(),
        );
        for i in 0..CASES {
            // send_setpoint: cflib refuses thrust outside 0..=0xFFFF, which u16 cannot hold.
            let (r, p, y) = (
                rng.f32_field(180.0),
                rng.f32_field(180.0),
                rng.f32_field(720.0),
            );
            let thrust = match i % 4 {
                0 => [0, 1, 999, 1000, 10001, 60000, 60001, u16::MAX][i / 4 % 8],
                _ => rng.u64() as u16,
            };
            cases.one(
                call(
                    proto,
                    "commander.send_setpoint",
                    &[f(r), f(p), f(y), n(thrust)],
                    &[],
                ),
                RpytSetpoint::from_cflib(r, p, y, thrust).encode(),
            );

            let ms = match i % 4 {
                0 => [0, 1, 100, u32::MAX][i / 4 % 4],
                _ => rng.u64() as u32,
            };
            cases.one(
                call(proto, "commander.send_notify_setpoint_stop", &[n(ms)], &[]),
                NotifySetpointsStop {
                    remain_valid_ms: ms,
                }
                .encode(),
            );

            let (vx, vy, vz, yr) = (
                rng.f32_field(5.0),
                rng.f32_field(5.0),
                rng.f32_field(5.0),
                rng.f32_field(720.0),
            );
            cases.one(
                call(
                    proto,
                    "commander.send_velocity_world_setpoint",
                    &[f(vx), f(vy), f(vz), f(yr)],
                    &[],
                ),
                GenericSetpoint::velocity_world(vx, vy, vz, yr, proto).encode(),
            );

            let (roll, pitch, yr, z) = (
                rng.f32_field(30.0),
                rng.f32_field(30.0),
                rng.f32_field(720.0),
                rng.f32_field(5.0),
            );
            cases.one(
                call(
                    proto,
                    "commander.send_zdistance_setpoint",
                    &[f(roll), f(pitch), f(yr), f(z)],
                    &[],
                ),
                GenericSetpoint::z_distance(roll, pitch, yr, z, proto).encode(),
            );

            let (vx, vy, yr, z) = (
                rng.f32_field(2.0),
                rng.f32_field(2.0),
                rng.f32_field(720.0),
                rng.f32_field(5.0),
            );
            cases.one(
                call(
                    proto,
                    "commander.send_hover_setpoint",
                    &[f(vx), f(vy), f(yr), f(z)],
                    &[],
                ),
                GenericSetpoint::hover(vx, vy, yr, z, proto).encode(),
            );

            let (x, y, z, yaw) = (
                rng.f32_field(100.0),
                rng.f32_field(100.0),
                rng.f32_field(10.0),
                rng.f32_field(360.0),
            );
            cases.one(
                call(
                    proto,
                    "commander.send_position_setpoint",
                    &[f(x), f(y), f(z), f(yaw)],
                    &[],
                ),
                GenericSetpoint::position(x, y, z, yaw).encode(),
            );

            // send_setpoint_manual: cflib raises outside 0..=100 %, we clamp; compare inside.
            let (roll, pitch, yr) = (
                rng.f32_field(60.0),
                rng.f32_field(60.0),
                rng.f32_field(720.0),
            );
            let pct = rng.f32_in(0.0, 100.0);
            let rate = rng.bool();
            cases.one(
                call(
                    proto,
                    "commander.send_setpoint_manual",
                    &[f(roll), f(pitch), f(yr), f(pct), b(rate)],
                    &[],
                ),
                GenericSetpoint::manual(roll, pitch, yr, pct, rate).encode(),
            );
        }
    }
    cases.check(PROTOS.len() * CASES * 7);
}

/// Thrust percentages on a fine grid: cflib computes `10001 + 0.01 * p * 49999` in double
/// and truncates, so any difference in the order of operations shows up at the integers.
#[test]
fn manual_thrust_grid_matches_cflib() {
    let mut cases = Cases::default();
    for k in 0..=2000u32 {
        let pct = k as f32 / 20.0;
        cases.one(
            call(
                12,
                "commander.send_setpoint_manual",
                &[f(0.0), f(0.0), f(0.0), f(pct), b(false)],
                &[],
            ),
            GenericSetpoint::manual(0.0, 0.0, 0.0, pct, false).encode(),
        );
    }
    cases.check(2001);
}

/// One full-state argument: an f32 within ±32.767 (cflib's `struct.pack('<h')` raises beyond
/// the i16 range, we clamp), avoiding the band where `v * 1000` is within one f32 rounding
/// step below a whole number. There we deliberately round to that number (so a decimal typed
/// as `0.7` gives 700 mm, see `FullState`) while cflib, handed the f32's exact double,
/// truncates to 699. Both rules agree everywhere else, since `f32 * 1000` is exact in double.
fn full_state_value(rng: &mut Rng, bound: f32) -> f32 {
    loop {
        let v = rng.f32_sym(bound);
        let x = f64::from(v) * 1000.0;
        let r = x.round();
        if x == r || (x - r).abs() > x.abs() * f64::from(f32::EPSILON) {
            return v;
        }
    }
}

#[test]
fn full_state_matches_cflib() {
    let mut rng = Rng::new(0xF011_57A7);
    let mut cases = Cases::default();
    let mut skipped_quats = 0;
    for proto in PROTOS {
        for _ in 0..CASES {
            let mut v3 = |bound: f32| -> [f32; 3] {
                std::array::from_fn(|_| full_state_value(&mut rng, bound))
            };
            let (pos, vel, acc, rates) = (v3(32.767), v3(10.0), v3(32.767), v3(32.767));
            let q = loop {
                let q = rng.quat();
                if !quat_near_rounding_edge(q) {
                    break q;
                }
                skipped_quats += 1;
            };
            let sp = GenericSetpoint::full_state(FullState {
                position: pos,
                velocity: vel,
                acceleration: acc,
                orientation: q,
                angular_rate: rates,
            });
            // cflib's rate arguments are really rad/s (it sends int(v * 1000) as mrad/s).
            cases.one(
                call(
                    proto,
                    "commander.send_full_state_setpoint",
                    &[
                        fs(&pos),
                        fs(&vel),
                        fs(&acc),
                        fs(&q),
                        f(rates[0]),
                        f(rates[1]),
                        f(rates[2]),
                    ],
                    &[],
                ),
                sp.encode(),
            );
        }
    }
    assert!(skipped_quats < PROTOS.len() * CASES / 20, "{skipped_quats}");
    cases.check(PROTOS.len() * CASES);
}

/// Decimal inputs on the mm grid (what a user types): we send the decimal text to cflib and
/// parse the same text as f32 here. Ours always yields the intended whole mm. cflib computes
/// `int(d * 1000)` on the double nearest the decimal, which for some decimals (1.005 m →
/// 1004.9999999999999) truncates to one mm less: a cflib quirk, pinned here so that every
/// difference is exactly that one.
#[test]
fn full_state_decimals_round_as_typed() {
    let mut rng = Rng::new(0xDEC1_3A15);
    let mut texts = Vec::new();
    for i in 0..1000 {
        let mm = match i {
            0 => 1005,
            1 => -1005,
            2 => 32767,
            3 => -32767,
            _ => rng.below(65535) as i64 - 32767,
        };
        texts.push((mm, format!("{}.{:03}", mm / 1000, (mm % 1000).abs())));
    }
    // Negative values above -1 m need the sign in front of the zero.
    let texts: Vec<(i64, String)> = texts
        .into_iter()
        .map(|(mm, t)| {
            if (-999..0).contains(&mm) {
                (mm, format!("-0.{:03}", -mm))
            } else {
                (mm, t)
            }
        })
        .collect();
    let requests: Vec<String> = texts
        .iter()
        .map(|(_, t)| {
            let z = "[0.0,0.0,0.0]";
            let q = "[0.0,0.0,0.0,1.0]";
            format!(
                "{{\"proto\":12,\"call\":\"commander.send_full_state_setpoint\",\
                 \"args\":[[{t},0.0,0.0],{z},{z},{q},0.0,0.0,0.0]}}"
            )
        })
        .collect();
    let Some(answers) = ask(&requests) else {
        return;
    };
    let mut cflib_short = 0;
    for ((mm, text), answer) in texts.iter().zip(&answers) {
        let v: f32 = text.parse().expect("decimal");
        let ours = GenericSetpoint::full_state(FullState {
            position: [v, 0.0, 0.0],
            velocity: [0.0; 3],
            acceleration: [0.0; 3],
            orientation: [0.0, 0.0, 0.0, 1.0],
            angular_rate: [0.0; 3],
        })
        .encode();
        let ours_x = i16::from_le_bytes([ours.data()[1], ours.data()[2]]);
        assert_eq!(i64::from(ours_x), *mm, "{text}: ours");
        let (_, data) = &answer.packets[0];
        let cflib_x = i64::from(i16::from_le_bytes([data[1], data[2]]));
        if cflib_x != *mm {
            // Truncation toward zero of a product just short of the whole number.
            assert_eq!(cflib_x, mm - mm.signum(), "{text}: cflib");
            cflib_short += 1;
        }
        assert_eq!(&data[3..], &ours.data()[3..], "{text}: rest of the packet");
    }
    // 1.005 is one of them, so the quirk is really exercised.
    assert!(cflib_short > 0);
}

// ---------------------------------------------------------------------------------------------
// Port 8: the high-level commander

#[test]
fn high_level_commander_matches_cflib() {
    let mut rng = Rng::new(0x4816_4C01);
    let mut cases = Cases::default();
    for proto in PROTOS {
        for i in 0..CASES {
            let gm = if i % 3 == 0 { 0 } else { rng.u8() };
            cases.one(
                call(proto, "hl.set_group_mask", &[n(gm)], &[]),
                HlCommand::set_group_mask(gm).encode(),
            );
            cases.one(
                call(proto, "hl.stop", &[], &[("group_mask", n(gm))]),
                HlCommand::stop(gm).encode(),
            );

            for (method, build) in [
                (
                    "hl.takeoff",
                    HlCommand::takeoff as fn(f32, f32, u8, Option<f32>) -> HlCommand,
                ),
                ("hl.land", HlCommand::land),
            ] {
                let h = rng.f32_field(5.0);
                let d = rng.f32_in(0.0, 30.0);
                let yaw = if rng.bool() {
                    None
                } else {
                    Some(rng.f32_field(7.0))
                };
                let yaw_json = yaw.map_or("null".to_owned(), f);
                cases.one(
                    call(
                        proto,
                        method,
                        &[f(h), f(d)],
                        &[("group_mask", n(gm)), ("yaw", yaw_json)],
                    ),
                    build(h, d, gm, yaw).encode(),
                );
            }

            let target = [rng.f32_field(10.0), rng.f32_field(10.0), rng.f32_field(5.0)];
            let (yaw, d) = (rng.f32_field(7.0), rng.f32_in(0.0, 30.0));
            let (relative, linear) = (rng.bool(), rng.bool());
            cases.one(
                call(
                    proto,
                    "hl.go_to",
                    &[f(target[0]), f(target[1]), f(target[2]), f(yaw), f(d)],
                    &[
                        ("relative", b(relative)),
                        ("linear", b(linear)),
                        ("group_mask", n(gm)),
                    ],
                ),
                HlCommand::go_to(target, yaw, d, relative, linear, gm, proto).encode(),
            );

            let id = rng.u8();
            let ts = rng.f32_field(4.0);
            let (rp, ry, rev) = (rng.bool(), rng.bool(), rng.bool());
            cases.one(
                call(
                    proto,
                    "hl.start_trajectory",
                    &[n(id), f(ts)],
                    &[
                        ("relative_position", b(rp)),
                        ("relative_yaw", b(ry)),
                        ("reversed", b(rev)),
                        ("group_mask", n(gm)),
                    ],
                ),
                HlCommand::start_trajectory(id, ts, rp, ry, rev, gm, proto).encode(),
            );

            // Ours refuses ids the firmware has no slot for (>= 10); cflib sends them anyway.
            let id = rng.below(10) as u8;
            let offset = match i % 4 {
                0 => [0, 132, 4095, u32::MAX][i / 4 % 4],
                _ => rng.u64() as u32,
            };
            let pieces = rng.u8();
            let ty = rng.below(2) as u8;
            cases.one(
                call(
                    proto,
                    "hl.define_trajectory",
                    &[n(id), n(offset), n(pieces)],
                    &[("type", n(ty))],
                ),
                HlCommand::define_trajectory(id, offset, pieces, TrajectoryType::from_byte(ty))
                    .expect("id < 10")
                    .encode(),
            );

            // Spiral: below protocol 8 cflib only prints a warning and sends nothing; our
            // constructor is not gated (no firmware of that age decodes SPIRAL either).
            let phi = match i % 8 {
                0 => [9.0, -9.0, std::f32::consts::TAU, -std::f32::consts::TAU][i / 8 % 4],
                _ => rng.f32_field(7.0),
            };
            let (r0, rf, dz) = (rng.f32_field(2.0), rng.f32_field(2.0), rng.f32_field(2.0));
            let d = rng.f32_in(0.0, 30.0);
            let (sideways, clockwise) = (rng.bool(), rng.bool());
            let ours = HlCommand::spiral(phi, r0, rf, dz, d, sideways, clockwise, gm);
            cases.packets(
                call(
                    proto,
                    "hl.spiral",
                    &[f(phi), f(r0), f(rf), f(dz), f(d)],
                    &[
                        ("sideways", b(sideways)),
                        ("clockwise", b(clockwise)),
                        ("group_mask", n(gm)),
                    ],
                ),
                if proto >= 8 {
                    vec![ours.encode()]
                } else {
                    vec![]
                },
            );
        }
    }
    cases.check(PROTOS.len() * CASES * 8);
}

// ---------------------------------------------------------------------------------------------
// Port 6, 9, 13, 15: localization, supervisor and platform

#[test]
fn localization_matches_cflib() {
    let mut rng = Rng::new(0x10CA_1120);
    let mut cases = Cases::default();
    for proto in PROTOS {
        for _ in 0..CASES {
            let pos = [
                rng.f32_field(100.0),
                rng.f32_field(100.0),
                rng.f32_field(10.0),
            ];
            cases.one(
                call(proto, "localization.send_extpos", &[fs(&pos)], &[]),
                ExternalPosition { position: pos }.encode(),
            );
            // Sent as four raw f32: no normalisation on either side, so any finite values.
            let q = if rng.bool() {
                rng.quat()
            } else {
                std::array::from_fn(|_| rng.f32_field(1.0))
            };
            cases.one(
                call(proto, "localization.send_extpose", &[fs(&pos), fs(&q)], &[]),
                LocalizationGeneric::ExternalPose(ExternalPose {
                    position: pos,
                    orientation: q,
                })
                .encode(),
            );
        }
    }
    cases.check(PROTOS.len() * CASES * 2);
}

#[test]
fn safety_and_platform_match_cflib() {
    let mut cases = Cases::default();
    // Every protocol version from 4 up, not just the gates: the routing is a comparison.
    for proto in 4..=13u8 {
        for arm in [true, false] {
            let ours = SafetyCommand::arming_request(arm, proto).encode();
            cases.one(
                call(proto, "supervisor.send_arming_request", &[b(arm)], &[]),
                ours,
            );
            // The deprecated PlatformService entry point forwards to the supervisor.
            cases.one(
                call(proto, "platform.send_arming_request", &[b(arm)], &[]),
                ours,
            );
            cases.one(
                call(proto, "platform.set_continous_wave", &[b(arm)], &[]),
                PlatformCommand::SetContinuousWave { enable: arm }.encode(),
            );
            cases.one(
                call(proto, "platform.send_user_notification", &[b(arm)], &[]),
                PlatformCommand::UserNotification { success: arm }.encode(),
            );
        }
        let recovery = SafetyCommand::crash_recovery(proto).encode();
        cases.one(
            call(proto, "supervisor.send_crash_recovery_request", &[], &[]),
            recovery,
        );
        cases.one(
            call(proto, "platform.send_crash_recovery_request", &[], &[]),
            recovery,
        );
        let stop = SafetyCommand::emergency_stop(proto).encode();
        let watchdog = SafetyCommand::emergency_stop_watchdog(proto).encode();
        for object in ["supervisor", "localization"] {
            cases.one(
                call(proto, &format!("{object}.send_emergency_stop"), &[], &[]),
                stop,
            );
            cases.one(
                call(
                    proto,
                    &format!("{object}.send_emergency_stop_watchdog"),
                    &[],
                    &[],
                ),
                watchdog,
            );
        }
        // Bitfield request (the reply is never fed, so no wait); cflib sends nothing below 12.
        cases.packets(
            call(
                proto,
                "supervisor._fetch_bitfield",
                &[],
                &[("timeout", n(0))],
            ),
            if proto >= 12 {
                vec![SupervisorQuery::StateBitfield.encode()]
            } else {
                vec![]
            },
        );
        // Connection start: the link-source probe, then, once the source reply names a
        // Crazyflie, the protocol version request.
        cases.one(
            call(proto, "platform._request_protocol_version", &[], &[]),
            SourceRequest.encode(),
        );
        cases.one(
            call(proto, "platform_version_request", &[], &[]),
            VersionRequest::ProtocolVersion.encode(),
        );
    }
    cases.check(10 * 16);
}

// ---------------------------------------------------------------------------------------------
// Port 2: parameters by name

fn name(rng: &mut Rng, max: usize) -> String {
    const CHARS: &[u8] = b"abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_";
    let len = 1 + rng.below(max as u64) as usize;
    (0..len)
        .map(|_| CHARS[rng.below(CHARS.len() as u64) as usize] as char)
        .collect()
}

const PARAM_KINDS: [ParamKind; 11] = [
    ParamKind::U8,
    ParamKind::U16,
    ParamKind::U32,
    ParamKind::U64,
    ParamKind::I8,
    ParamKind::I16,
    ParamKind::I32,
    ParamKind::I64,
    ParamKind::F16,
    ParamKind::F32,
    ParamKind::F64,
];

/// A value of `kind` as JSON text for cflib and as our typed value, from the same random
/// bits; every fourth or so an edge value.
fn param_value(rng: &mut Rng, kind: ParamKind, i: usize) -> (String, ParamValue) {
    let bits = rng.u64();
    let edge = rng.below(4) == 0;
    match kind {
        ParamKind::U8 => (n(bits as u8), ParamValue::U8(bits as u8)),
        ParamKind::U16 => (n(bits as u16), ParamValue::U16(bits as u16)),
        ParamKind::U32 => (n(bits as u32), ParamValue::U32(bits as u32)),
        ParamKind::U64 => {
            let v = if edge { u64::MAX } else { bits };
            (n(v), ParamValue::U64(v))
        }
        ParamKind::I8 => (n(bits as i8), ParamValue::I8(bits as i8)),
        ParamKind::I16 => (n(bits as i16), ParamValue::I16(bits as i16)),
        ParamKind::I32 => (n(bits as i32), ParamValue::I32(bits as i32)),
        ParamKind::I64 => {
            let v = if edge { i64::MIN } else { bits as i64 };
            (n(v), ParamValue::I64(v))
        }
        ParamKind::F16 => {
            // cflib packs with struct '<e' (round half to even) and raises on
            // overflow (|v| >= 65520), where ours saturates to infinity.
            let v = if edge {
                [65504.0, -65504.0, 65519.99, 6.1e-5, 5.96e-8, 2.98e-8, -0.0][i % 7]
            } else {
                // All magnitudes from subnormal half floats to the largest.
                rng.f32_sym(65519.0) * 10f32.powi(-(rng.below(10) as i32))
            };
            (
                f(v),
                ParamValue::from_f64(ParamKind::F16, f64::from(v)).expect("float"),
            )
        }
        ParamKind::F32 => {
            let v = rng.f32_field(1000.0);
            (f(v), ParamValue::F32(v))
        }
        ParamKind::F64 => {
            let v = loop {
                let v = f64::from_bits(bits ^ rng.u64());
                if v.is_finite() {
                    break v;
                }
            };
            (format!("{v:?}"), ParamValue::F64(v))
        }
    }
}

#[test]
fn param_set_by_name_matches_cflib() {
    let mut rng = Rng::new(0x9A2A_3501);
    let mut cases = Cases::default();
    for proto in PROTOS {
        for i in 0..CASES * 2 {
            let kind = PARAM_KINDS[i % PARAM_KINDS.len()];
            let (text, value) = param_value(&mut rng, kind, i);
            // cflib joins group and name with '.', and splits at every '.': names carry none.
            // Both must fit: 1 + group + 1 + name + 1 + 1 + size <= 30 (see the test below).
            let group = name(&mut rng, 13);
            let pname = name(&mut rng, 26 - kind.size() - group.len());
            let request = call(
                proto,
                "param.set_value_raw",
                &[format!("\"{group}.{pname}\""), n(kind.code()), text.clone()],
                &[],
            );
            let ours = SetByName::new(&group, &pname, value).expect("names fit");
            cases.one(request, ParamMisc::SetByName(ours).encode());
        }
    }
    cases.check(PROTOS.len() * CASES * 2);
}

/// Writes and reads by TOC id (channels 2 and 1) through our `ParamClient`, against cflib's
/// `Param.set_value` and `request_param_update` on the same TOC. Both refuse read-only
/// parameters before sending.
#[test]
fn param_toc_write_and_read_match_cflib() {
    let mut rng = Rng::new(0x9A2A_3503);
    let mut cases = Cases::default();
    for proto in PROTOS {
        for i in 0..CASES * 2 {
            let kind = PARAM_KINDS[i % PARAM_KINDS.len()];
            let read_only = rng.below(8) == 0;
            // Type byte: the kind, plus random core/extended flags and maybe read-only.
            let flags = (rng.u8() & 0x30) | if read_only { 0x40 } else { 0 };
            let id = rng.u64() as u16;
            let item = TocItem::new(id, kind.code() | flags, "grp", "par").expect("toc item");
            let other = TocItem::new(id ^ 0x0101, 0x06, "grp", "other").expect("toc item");
            let toc_json = format!(
                "[[{id},{},\"grp\",\"par\"],[{},6,\"grp\",\"other\"]]",
                item.type_byte(),
                id ^ 0x0101
            );
            let request = |method: &str, args: &str| {
                format!(
                    "{{\"proto\":{proto},\"call\":\"param_toc\",\"toc\":{toc_json},\
                     \"method\":\"{method}\",\"args\":[{args}]}}"
                )
            };
            let mut client = ParamClient::new(ParamClientConfig::default());
            client.set_toc(Toc::new([item, other]));
            let now = Timestamp::from_millis(1);

            let (text, value) = param_value(&mut rng, kind, i);
            let write = request("set_value", &format!("\"grp.par\",{text}"));
            match client.write("grp.par", value, now) {
                Ok((_, step)) => cases.packets(write, step.send),
                Err(ParamError::ReadOnly(_)) => cases.refused(write),
                Err(e) => panic!("write refused: {e}"),
            }
            let (_, step) = client.read("grp.par", now).expect("read");
            cases.packets(request("request_param_update", "\"grp.par\""), step.send);
        }
    }
    cases.check(PROTOS.len() * CASES * 4);
}

/// GET_DEFAULT_VALUE_V2 (port 2 channel 3, command 8), which cflib uses from protocol 11 on.
/// Below 11 cflib falls back to the ambiguous V1 command; ours speaks only V2 (documented on
/// `ParamClient::get_default_value`), so only 11 and 12 are compared.
#[test]
fn param_default_value_request_matches_cflib() {
    let mut rng = Rng::new(0x9A2A_3504);
    let mut cases = Cases::default();
    for proto in [11, 12] {
        for i in 0..CASES {
            let kind = PARAM_KINDS[i % PARAM_KINDS.len()];
            let id = if i < 2 {
                [0, u16::MAX][i]
            } else {
                rng.u64() as u16
            };
            let item = TocItem::new(id, kind.code() | 0x10, "grp", "par").expect("toc item");
            let mut client = ParamClient::new(ParamClientConfig::default());
            client.set_toc(Toc::new([item]));
            let (_, step) = client
                .get_default_value("grp.par", Timestamp::from_millis(1))
                .expect("request");
            cases.packets(
                format!(
                    "{{\"proto\":{proto},\"call\":\"param_toc\",\
                     \"toc\":[[{id},{},\"grp\",\"par\"]],\"method\":\"get_default_value\",\
                     \"args\":[\"grp.par\"]}}",
                    kind.code() | 0x10
                ),
                step.send,
            );
        }
    }
    cases.check(2 * CASES);
}

/// Where ours refuses a name as too long, cflib would put more than 30 bytes in the packet
/// (its `set_value_raw` does not check): the limit is the packet's, not ours.
#[test]
fn param_name_limit_is_the_packet_limit() {
    let mut rng = Rng::new(0x9A2A_3502);
    let mut requests = Vec::new();
    let mut ours_ok = Vec::new();
    for _ in 0..CASES {
        let (group, pname) = (name(&mut rng, 20), name(&mut rng, 20));
        ours_ok.push(SetByName::new(&group, &pname, ParamValue::F32(1.0)).is_ok());
        requests.push(call(
            12,
            "param.set_value_raw",
            &[format!("\"{group}.{pname}\""), n(6), f(1.0)],
            &[],
        ));
    }
    let Some(answers) = ask(&requests) else {
        return;
    };
    assert!(ours_ok.iter().any(|&ok| ok) && ours_ok.iter().any(|&ok| !ok));
    for ((request, ok), answer) in requests.iter().zip(&ours_ok).zip(&answers) {
        let len = answer.packets[0].1.len();
        assert_eq!(*ok, len <= 30, "{request}: cflib built {len} bytes");
    }
}

// ---------------------------------------------------------------------------------------------
// Ports 2 and 5 channel 0: the TOC download

/// Our `TocFetcher` and cflib's, fed the same firmware replies (info, then every item in
/// order), must send the same requests: GET_INFO_V2, then GET_ITEM_V2 for ids 0..count.
/// Ours keeps up to `window` requests in flight; the requests themselves are the same.
#[test]
fn toc_download_matches_cflib() {
    let mut rng = Rng::new(0x70C0_0001);
    let mut cases = Cases::default();
    for proto in PROTOS {
        for i in 0..CASES / 4 {
            let port = if i % 2 == 0 { port::LOG } else { port::PARAM };
            let count = match i {
                0 | 1 => 0,
                2 | 3 => 1,
                _ => 1 + rng.below(60) as u16,
            };
            let items: Vec<TocItem> = (0..count)
                .map(|id| {
                    let ty = if port == port::LOG {
                        LOG_TYPES[rng.below(8) as usize].code()
                    } else {
                        PARAM_KINDS[rng.below(11) as usize].code() | (rng.u8() & 0x70)
                    };
                    let (g, n) = (name(&mut rng, 10), name(&mut rng, 10));
                    TocItem::new(id, ty, &g, &n).expect("toc item")
                })
                .collect();
            let info = TocReply::Info {
                info: TocInfo {
                    count,
                    crc32: rng.u64() as u32,
                },
                limits: (port == port::LOG).then_some(LogLimits {
                    max_blocks: 16,
                    max_ops: 128,
                }),
            };
            let replies: Vec<Packet> = std::iter::once(info.encode_on(port))
                .chain(
                    items
                        .iter()
                        .map(|t| TocReply::Item(t.clone()).encode_on(port)),
                )
                .collect();

            let window = 1 + (i % 4) as u16;
            let config = TocFetcherConfig {
                window,
                ..TocFetcherConfig::default()
            };
            let mut fetcher = TocFetcher::new(port, port == port::LOG, config);
            let now = Timestamp::from_millis(1);
            let mut sent = fetcher.start(now).send;
            for reply in &replies {
                sent.extend(fetcher.handle(reply, now, &mut NoTocCache).send);
            }
            let toc = fetcher.take_outcome().expect("finished").expect("toc").toc;
            assert_eq!(toc.len(), usize::from(count));

            let hex: Vec<String> = replies
                .iter()
                .map(|p| {
                    let h: String = p.data().iter().map(|b| format!("{b:02x}")).collect();
                    format!("\"{h}\"")
                })
                .collect();
            cases.packets(
                format!(
                    "{{\"proto\":{proto},\"call\":\"toc_fetch\",\"port\":{port},\
                     \"replies\":[{}]}}",
                    hex.join(",")
                ),
                sent,
            );
        }
    }
    cases.check(PROTOS.len() * CASES / 4);
}

// ---------------------------------------------------------------------------------------------
// Port 5: log blocks through cflib's LogConfig and a fake TOC

const LOG_TYPES: [LogType; 8] = [
    LogType::U8,
    LogType::U16,
    LogType::U32,
    LogType::I8,
    LogType::I16,
    LogType::I32,
    LogType::F32,
    LogType::F16,
];

/// Our side of a log session: a fresh [`LogClient`] connected to a simulated Crazyflie that
/// serves `toc` (from the cache, by CRC) and acknowledges every control command, then one
/// block built from `spec` and started, stopped and deleted. Returns what the client sent
/// for the block, in order.
fn log_client_session(toc: &Toc, spec: &LogBlockSpec, period_ms: u16) -> Vec<Packet> {
    const CRC: u32 = 0x5EED_0C0C;
    let mut cache = MemoryTocCache::new();
    cache.put(CRC, toc);
    let mut client = LogClient::new(LogClientConfig::default());
    let now = Timestamp::from_millis(1);
    // Acknowledge everything the client sends until it goes quiet; keep the block commands.
    let mut sent = Vec::new();
    let mut pending = VecDeque::from(client.connect(now).send);
    while let Some(p) = pending.pop_front() {
        let reply = match p.channel() {
            0 => TocReply::Info {
                info: TocInfo {
                    count: toc.len() as u16,
                    crc32: CRC,
                },
                limits: Some(LogLimits {
                    max_blocks: 16,
                    max_ops: 128,
                }),
            }
            .encode_on(port::LOG),
            _ => {
                let data = p.data();
                if data[0] != CMD_RESET {
                    sent.push(p);
                }
                LogControlReply {
                    command: data[0],
                    block: data.get(1).copied().unwrap_or(0),
                    errno: 0,
                }
                .encode()
            }
        };
        pending.extend(client.handle(&reply, now, &mut cache).send);
        if pending.is_empty() && client.is_ready() && sent.is_empty() {
            let (_, step) = client.create_block(spec, now).expect("block");
            pending.extend(step.send);
        }
    }
    let id = 1;
    for step in [
        client.start_block(id, period_ms, now),
        client.stop_block(id, now),
        client.delete_block(id, now),
    ] {
        let mut pending = VecDeque::from(step.expect("block command").send);
        while let Some(p) = pending.pop_front() {
            let data = p.data();
            let reply = LogControlReply {
                command: data[0],
                block: data[1],
                errno: 0,
            }
            .encode();
            sent.push(p);
            pending.extend(client.handle(&reply, now, &mut cache).send);
        }
    }
    sent
}

#[test]
fn log_blocks_match_cflib() {
    let mut rng = Rng::new(0x106B_10C5);
    let mut cases = Cases::default();
    for proto in PROTOS {
        for i in 0..CASES {
            // A TOC of 12 variables with random distinct ids (both bytes used) and types.
            let base = rng.u64() as u16;
            let items: Vec<TocItem> = (0..12u16)
                .map(|k| {
                    let ty = LOG_TYPES[rng.below(8) as usize];
                    let id = base.wrapping_add(k * 5419);
                    TocItem::new(id, ty.code(), &format!("g{k}"), &format!("v{k}"))
                        .expect("toc item")
                })
                .collect();
            let toc = Toc::new(items.clone());
            // Up to 9 variables (one CREATE packet, see the next test for more), within the
            // 26 data bytes both sides enforce. Either every variable names its fetch type or
            // none does: cflib moves untyped variables behind the typed ones (next test).
            let typed = rng.bool();
            let mut spec = LogBlockSpec::new();
            let mut vars = Vec::new();
            let mut bytes = 0;
            for _ in 0..1 + rng.below(9) {
                let item = &items[rng.below(items.len() as u64) as usize];
                let full = item.full_name();
                let fetch = LOG_TYPES[rng.below(8) as usize];
                let size = if typed {
                    fetch.size()
                } else {
                    LogType::from_code(item.type_byte()).expect("type").size()
                };
                if bytes + size > 26 {
                    break;
                }
                bytes += size;
                if typed {
                    spec = spec.var_as(&full, fetch);
                    vars.push(format!("[\"{full}\",\"{}\"]", fetch.name()));
                } else {
                    spec = spec.var(&full);
                    vars.push(format!("[\"{full}\",null]"));
                }
            }
            // cflib's period is int(ms / 10) and must be 1..=254; LogClient sends that START
            // for multiples of 10 ms (and START_BLOCK_V2 for others, where cflib would
            // silently round down), so cflib gets the odd milliseconds and we do not.
            let period_10ms = 1 + rng.below(254) as u8;
            let ops_list = ["create", "start", "stop", "delete"];
            let toc_json: Vec<String> = items
                .iter()
                .map(|t| {
                    format!(
                        "[{},{},\"{}\",\"{}\"]",
                        t.id(),
                        t.type_byte(),
                        t.group(),
                        t.name()
                    )
                })
                .collect();
            let request = format!(
                "{{\"proto\":{proto},\"call\":\"log\",\"toc\":[{}],\"vars\":[{}],\
                 \"period_ms\":{},\"ops\":[{}]}}",
                toc_json.join(","),
                vars.join(","),
                u32::from(period_10ms) * 10 + (i as u32 % 10),
                ops_list.map(|o| format!("\"{o}\"")).join(",")
            );
            // Both number the first block of a session 1.
            cases.packets(
                request,
                log_client_session(&toc, &spec, u16::from(period_10ms) * 10),
            );
        }
    }
    cases.check(PROTOS.len() * CASES);
}

/// Two cflib `LogConfig` quirks, pinned so a cflib change shows up here (ours has neither):
/// variables added without a fetch type are moved behind the typed ones (cflib resolves them
/// only in `add_config`), and a block of more than 9 variables leaves the 10th variable's type
/// byte dangling at the end of the 30-byte CREATE, then sends that variable again in the
/// APPEND. The firmware reads (30 - 2) / 3 = 9 ops and ignores the extra byte
/// (crazyflie-firmware: src/modules/src/log.c), so the block comes out right; ours sends 29.
#[test]
fn log_config_quirks() {
    let toc: Vec<String> = (1..=11)
        .map(|k| format!("[{k},{},\"g\",\"v{k}\"]", LogType::U8.code()))
        .collect();
    let all: Vec<String> = (1..=11).map(|k| format!("[\"g.v{k}\",null]")).collect();
    let requests = [
        format!(
            "{{\"proto\":12,\"call\":\"log\",\"toc\":[{}],\"vars\":[[\"g.v1\",null],\
             [\"g.v2\",\"int16_t\"]],\"period_ms\":100,\"ops\":[\"create\"]}}",
            toc.join(",")
        ),
        format!(
            "{{\"proto\":12,\"call\":\"log\",\"toc\":[{}],\"vars\":[{}],\"period_ms\":100,\
             \"ops\":[\"create\"]}}",
            toc.join(","),
            all.join(",")
        ),
    ];
    let Some(answers) = ask(&requests) else {
        return;
    };
    // g.v1 (id 1, untyped) was added first but comes second.
    assert_eq!(show(&answers[0].packets), "[5D] 0601550200110100");
    let items = (1..=11).map(|k| TocItem::new(k, LogType::U8.code(), "g", &format!("v{k}")));
    let toc = Toc::new(items.map(|i| i.expect("toc item")));
    let spec = (1..=11).fold(LogBlockSpec::new(), |s, k| s.var(&format!("g.v{k}")));
    let ours = log_client_session(&toc, &spec, 100);
    let ops = |ids: std::ops::RangeInclusive<u16>| {
        LogOps::new(ids.map(|id| LogOp::toc(id, LogType::U8)).collect()).expect("ops")
    };
    let (create, append) = (ours[0], ours[1]);
    assert_eq!(
        create,
        LogControl::CreateBlock {
            block: 1,
            ops: ops(1..=9),
        }
        .encode()
    );
    let (h, cflib_create) = &answers[1].packets[0];
    assert_eq!(*h, create.header().byte());
    assert_eq!(cflib_create.len(), 30);
    assert_eq!(&cflib_create[..29], create.data());
    assert_eq!(cflib_create[29], 0x11, "the 10th variable's type byte");
    assert_eq!(
        answers[1].packets[1],
        (append.header().byte(), append.data().to_vec())
    );
}

// ---------------------------------------------------------------------------------------------
// Quaternion compression (cflib: utils/encoding.py)

#[test]
fn quaternion_compression_matches_cflib() {
    let mut rng = Rng::new(0x9A7E_2103);
    let mut cases = Cases::default();
    let mut skipped = 0;
    while cases.0.len() < 2000 {
        let q = rng.quat();
        if quat_near_rounding_edge(q) {
            skipped += 1;
            continue;
        }
        cases.ret(
            call(12, "encoding.compress_quaternion", &[fs(&q)], &[]),
            u64::from(quat::compress(q)),
        );
    }
    assert!(skipped < 100, "{skipped} quaternions near a rounding edge");
    cases.check(2000);
}

// ---------------------------------------------------------------------------------------------
// The oracle itself: it must reproduce the published vectors (§9.2 of the protocol reference)

#[test]
fn oracle_reproduces_published_vectors() {
    let h = "0.7071067811865476";
    let vectors = [
        (
            "{\"proto\":12,\"call\":\"commander.send_setpoint\",\"args\":[1.0,2.0,3.0,40000]}",
            "[3C] 0000803f000000c000004040409c",
        ),
        (
            "{\"proto\":8,\"call\":\"commander.send_velocity_world_setpoint\",\
             \"args\":[0.5,-0.25,0.1,30.0]}",
            "[7C] 010000003f000080becdcccc3d0000f0c1",
        ),
        (
            &*format!(
                "{{\"proto\":12,\"call\":\"commander.send_full_state_setpoint\",\"args\":\
                 [[1.0,-0.5,0.75],[0.1,0.2,-0.3],[0.0,0.0,1.5],[0,0,{h},{h}],0.0,0.0,0.5]}}"
            ),
            "[7C] 06e8030cfeee026400c800d4fe00000000dc05ff01008000000000f401",
        ),
        (
            "{\"proto\":7,\"call\":\"hl.go_to\",\"args\":[1.0,-1.0,0.5,0.0,3.0]}",
            "[8C] 0400000000803f000080bf0000003f0000000000004040",
        ),
        (
            "{\"proto\":9,\"call\":\"hl.start_trajectory\",\"args\":[1,1.0],\
             \"kwargs\":{\"relative_position\":true}}",
            "[8C] 05000100010000803f",
        ),
        (
            "{\"proto\":10,\"call\":\"supervisor.send_emergency_stop\"}",
            "[6D] 03",
        ),
        (
            "{\"proto\":12,\"call\":\"param.set_value_raw\",\
             \"args\":[\"stabilizer.estimator\",8,2]}",
            "[2F] 0073746162696c697a657200657374696d61746f72000802",
        ),
        (
            "{\"proto\":12,\"call\":\"log\",\"toc\":[[291,7,\"stateEstimate\",\"x\"],\
             [4,7,\"pm\",\"vbat\"]],\"vars\":[[\"stateEstimate.x\",\"float\"],\
             [\"pm.vbat\",\"FP16\"]],\"period_ms\":100,\"ops\":[\"create\",\"start\"]}",
            "[5D] 0601772301880400, [5D] 03010a",
        ),
        (
            "{\"proto\":12,\"call\":\"commander.send_stop_setpoint\"}",
            "[7C] 00",
        ),
        (
            "{\"proto\":12,\"call\":\"commander.send_notify_setpoint_stop\",\"args\":[0]}",
            "[7D] 0000000000",
        ),
        (
            "{\"proto\":12,\"call\":\"commander.send_zdistance_setpoint\",\
             \"args\":[5.0,-5.0,0.0,0.4]}",
            "[7C] 090000a0400000a0c000000000cdcccc3e",
        ),
        (
            "{\"proto\":8,\"call\":\"commander.send_hover_setpoint\",\"args\":[0.2,0.0,10.0,0.5]}",
            "[7C] 05cdcc4c3e00000000000020c10000003f",
        ),
        (
            "{\"proto\":12,\"call\":\"commander.send_position_setpoint\",\
             \"args\":[1.0,2.0,0.5,90.0]}",
            "[7C] 070000803f000000400000003f0000b442",
        ),
        (
            "{\"proto\":12,\"call\":\"commander.send_setpoint_manual\",\
             \"args\":[0.0,0.0,0.0,50.0,false]}",
            "[7C] 0b000000000000008000000000b88800",
        ),
        (
            "{\"proto\":12,\"call\":\"hl.takeoff\",\"args\":[0.5,2.0],\"kwargs\":{\"yaw\":null}}",
            "[8C] 07000000003f000000000100000040",
        ),
        (
            "{\"proto\":12,\"call\":\"hl.go_to\",\"args\":[0.0,0.0,0.2,1.5708,2.0],\
             \"kwargs\":{\"relative\":true,\"linear\":true,\"group_mask\":1}}",
            "[8C] 0c0101010000000000000000cdcc4c3ef90fc93f00000040",
        ),
        (
            "{\"proto\":12,\"call\":\"hl.define_trajectory\",\"args\":[1,0,10]}",
            "[8C] 06010100000000000a",
        ),
        (
            "{\"proto\":12,\"call\":\"hl.start_trajectory\",\"args\":[1,1.0],\
             \"kwargs\":{\"relative_position\":true}}",
            "[8C] 0d00010000010000803f",
        ),
        (
            "{\"proto\":12,\"call\":\"localization.send_extpose\",\
             \"args\":[[1.0,2.0,3.0],[0.0,0.0,0.0,1.0]]}",
            "[6D] 080000803f00000040000040400000000000000000000000000000803f",
        ),
        (
            "{\"proto\":10,\"call\":\"supervisor.send_arming_request\",\"args\":[true]}",
            "[DC] 0101",
        ),
        (
            "{\"proto\":12,\"call\":\"supervisor.send_emergency_stop_watchdog\"}",
            "[9D] 04",
        ),
        (
            "{\"proto\":12,\"call\":\"supervisor._fetch_bitfield\",\"kwargs\":{\"timeout\":0}}",
            "[9C] 0c",
        ),
        (
            "{\"proto\":12,\"call\":\"platform._request_protocol_version\"}",
            "[FD] 00",
        ),
    ];
    let requests: Vec<String> = vectors.iter().map(|(r, _)| r.to_string()).collect();
    let Some(answers) = ask(&requests) else {
        return;
    };
    for ((request, expected), answer) in vectors.iter().zip(&answers) {
        assert_eq!(show(&answer.packets), *expected, "{request}");
    }
    // #34: quaternion compression.
    let h = "0.7071067811865476";
    let quats = [
        ("[0,0,0,1]".to_owned(), 0xC000_0000),
        (format!("[0,0,{h},{h}]"), 0x8000_01FF),
        ("[0.5,0.5,0.5,0.5]".to_owned(), 0x1695_A569),
        ("[0.1,-0.2,0.3,-0.927]".to_owned(), 0xE482_46D9),
    ];
    let requests: Vec<String> = quats
        .iter()
        .map(|(q, _)| {
            call(
                12,
                "encoding.compress_quaternion",
                std::slice::from_ref(q),
                &[],
            )
        })
        .collect();
    let Some(answers) = ask(&requests) else {
        return;
    };
    for ((q, expected), answer) in quats.iter().zip(&answers) {
        assert_eq!(answer.ret, Some(*expected), "{q}");
    }
}
