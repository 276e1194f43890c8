//! The shipped fleet and scenarios validate; every broken scenario gives its own error; no
//! input makes the parser panic.

#![allow(clippy::unwrap_used)] // test helpers panic on setup failure by design

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use streamline_station::config::{self, ErrorKind, FleetSource, Mode, Role};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

const SHIPPED: &[&str] = &[
    "sncf",
    "sncf_hard",
    "tvnc",
    "tvnc_hard",
    "tvc",
    "tvc_hard",
    "sole",
    "sole_hard",
];

#[test]
fn shipped_fleet_validates() {
    let path = root().join("config/fleet.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let fleet = config::parse_fleet(&text, "config/fleet.toml").unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(fleet.crazyflies().iter().filter(|c| c.enabled).count(), 12);
    let cf21 = &fleet.types()["cf21"];
    assert_eq!(
        (cf21.battery_warning_v, cf21.battery_critical_v),
        (3.8, 3.7)
    );
}

#[test]
fn every_shipped_scenario_validates() {
    for name in SHIPPED {
        let path = root().join("scenarios").join(format!("{name}.toml"));
        let s = config::load(&path, &mut |p| std::fs::read_to_string(p))
            .unwrap_or_else(|e| panic!("{name}:\n{e}"));
        assert_eq!(s.name(), *name);
        for p in &s.timeline().paths {
            assert!(
                p.end_s() <= s.duration_s(),
                "{name}: path of {} ends at {} s",
                s.agents()[p.agent].id,
                p.end_s()
            );
        }
        for b in &s.radio().budget {
            assert!(b.needed_pps <= b.capacity_pps, "{name}: {b:?}");
        }
    }
}

#[test]
fn paper_scenarios_match_the_paper() {
    let load = |n: &str| {
        config::load(&root().join(format!("scenarios/{n}.toml")), &mut |p| {
            std::fs::read_to_string(p)
        })
        .unwrap_or_else(|e| panic!("{e}"))
    };

    let s = load("sncf");
    assert_eq!(s.agents().len(), 6);
    let Mode::Sncf(m) = s.mode() else {
        panic!("sncf mode")
    };
    assert_eq!(m.exclusion_radius_m, 0.4);
    let ev: Vec<(f64, &str)> = s
        .timeline()
        .events
        .iter()
        .map(|e| (e.t_s, s.agents()[e.agent].id.as_str()))
        .collect();
    assert_eq!(ev, [(2.0, "cf4"), (12.0, "cf5")]);

    let s = load("tvnc");
    assert_eq!(s.agents().len(), 6);
    let roles: Vec<Role> = s.agents().iter().map(|a| a.role).collect();
    assert_eq!(roles[..3], [Role::Cooperative; 3]);
    assert_eq!(roles[3..], [Role::Noncooperative; 3]);
    assert_eq!(s.timeline().paths.len(), 3);

    let s = load("tvc");
    assert_eq!((s.agents().len(), s.teams().len()), (6, 2));
    let Mode::Tvc(m) = s.mode() else {
        panic!("tvc mode")
    };
    assert_eq!((m.speed_mps, m.delta_m, m.n_tau), (0.3, 0.15, 3));

    // The paper's cooperative teams fly to translated formations (a uniform flow reaches them).
    for n in ["tvnc", "tvc", "tvc_hard", "tvnc_hard"] {
        let s = load(n);
        for (i, t) in s.teams().iter().enumerate() {
            if t.role == Role::Cooperative {
                assert!(
                    s.formation_deviation_m(i).unwrap() < 1e-9,
                    "{n} team {}",
                    t.name
                );
            }
        }
    }
    // Bring one goal of the west team 0.5 m closer: displacements 3.8, 3.8, 3.3 m.
    let text = shipped_text("tvc").replacen("[1.8, 0.5]]", "[1.3, 0.5]]", 1);
    let s = parse_with_fleet(&text, &fleet_text()).unwrap();
    let d = s.formation_deviation_m(0).unwrap();
    assert!((d - 1.0 / 3.0).abs() < 1e-9, "{d}");
    assert_eq!(s.formation_deviation_m(7), None);

    let s = load("sole");
    assert_eq!(s.agents().len(), 4);
    let Mode::Sole(m) = s.mode() else {
        panic!("sole mode")
    };
    let ys: Vec<f64> = m.rows.iter().map(|r| r.y_m).collect();
    assert_eq!(ys, [-1.15, -0.20, 1.10]);
    assert_eq!(m.rows.iter().map(|r| r.obstacles.len()).sum::<usize>(), 8);
    assert_eq!((s.arena().min_m[0], s.arena().max_m[1]), (-2.5, 2.5));
}

#[test]
fn harder_scenarios_are_harder() {
    let load = |n: &str| {
        config::load(&root().join(format!("scenarios/{n}.toml")), &mut |p| {
            std::fs::read_to_string(p)
        })
        .unwrap_or_else(|e| panic!("{e}"))
    };
    let gap = |s: &config::Scenario| {
        let t: Vec<f64> = s.timeline().events.iter().map(|e| e.t_s).collect();
        t.windows(2)
            .map(|w| w[1] - w[0])
            .fold(f64::INFINITY, f64::min)
    };
    let (easy, hard) = (load("sncf"), load("sncf_hard"));
    assert!(hard.agents().len() > easy.agents().len());
    assert!(gap(&hard) < gap(&easy));
    for m in ["tvnc", "tvc"] {
        assert!(
            load(&format!("{m}_hard")).agents().len() > load(m).agents().len(),
            "{m}"
        );
    }
    let obstacles = |s: &config::Scenario| match s.mode() {
        Mode::Sole(m) => m.rows.iter().map(|r| r.obstacles.len()).sum::<usize>(),
        _ => 0,
    };
    assert!(obstacles(&load("sole_hard")) > obstacles(&load("sole")));
}

fn shipped_text(name: &str) -> String {
    std::fs::read_to_string(root().join(format!("scenarios/{name}.toml"))).unwrap()
}

fn fleet_text() -> String {
    std::fs::read_to_string(root().join("config/fleet.toml")).unwrap()
}

/// Parses scenario text against the given fleet text.
fn parse_with_fleet(text: &str, fleet: &str) -> Result<config::Scenario, config::ConfigErrors> {
    let mut resolve = |_: &str| {
        Ok(FleetSource {
            name: "config/fleet.toml".into(),
            text: fleet.into(),
        })
    };
    config::parse_scenario(text, "s.toml", &mut resolve)
}

#[test]
fn fleet_errors_name_the_fleet_file() {
    let fleet = fleet_text().replace("id = \"cf3\"", "id = \"cf2\"");
    let errs = parse_with_fleet(&shipped_text("sncf"), &fleet).unwrap_err();
    let e = &errs.errors()[0];
    assert_eq!(e.file, "config/fleet.toml");
    assert_eq!(e.path.to_string(), "crazyflies[2].id");
    assert_eq!(e.kind, ErrorKind::Duplicate);
    assert_eq!(
        (e.line, e.column),
        (fleet_line(&fleet, "id = \"cf2\"", 2), 6)
    );
}

/// 1-based line of the `nth` (1-based) occurrence of `needle`.
fn fleet_line(text: &str, needle: &str, nth: usize) -> usize {
    text.lines()
        .enumerate()
        .filter(|(_, l)| l.contains(needle))
        .nth(nth - 1)
        .map_or(0, |(i, _)| i + 1)
}

#[test]
fn fleet_checks_types_uris_and_voltages() {
    let fleet = fleet_text()
        .replacen("type = \"cf21\"", "type = \"cf20\"", 1)
        .replacen(
            "uri = \"radio://0/80/2M/E7E7E7E702\"",
            "uri = \"radio://0\"",
            1,
        )
        .replacen("battery_critical_v = 3.7", "battery_critical_v = 3.9", 1);
    let errs = config::parse_fleet(&fleet, "fleet.toml").unwrap_err();
    let kinds: Vec<(String, ErrorKind)> = errs
        .errors()
        .iter()
        .map(|e| (e.path.to_string(), e.kind))
        .collect();
    assert_eq!(
        kinds,
        [
            (
                "types.cf21.battery_critical_v".to_owned(),
                ErrorKind::OutOfRange
            ),
            ("crazyflies[0].type".to_owned(), ErrorKind::UnknownName),
            ("crazyflies[1].uri".to_owned(), ErrorKind::OutOfRange),
        ]
    );
}

#[test]
fn a_disabled_crazyflie_cannot_fly() {
    let text = shipped_text("sncf").replace("\"cf6\"]", "\"sim1\"]");
    let errs = parse_with_fleet(&text, &fleet_text()).unwrap_err();
    assert_eq!(errs.errors()[0].kind, ErrorKind::Combination);
    assert!(errs.errors()[0].message.contains("disabled"), "{errs}");
}

#[test]
fn missing_fleet_file_is_reported_at_fleet_file() {
    let mut resolve = |p: &str| Err(format!("{p}: no such file"));
    let errs = config::parse_scenario(&shipped_text("sncf"), "s.toml", &mut resolve).unwrap_err();
    let e = &errs.errors()[0];
    assert_eq!(
        (e.kind, e.path.to_string()),
        (ErrorKind::Io, "fleet.file".to_owned())
    );
    assert_eq!(e.given, "\"../config/fleet.toml\"");
}

#[test]
fn load_reports_an_unreadable_scenario() {
    let errs = config::load(Path::new("/nonexistent/s.toml"), &mut |p| {
        std::fs::read_to_string(p)
    })
    .unwrap_err();
    assert_eq!(errs.errors()[0].kind, ErrorKind::Io);
    assert!(
        errs.to_string()
            .starts_with("/nonexistent/s.toml:1:1: (document): cannot read"),
        "{errs}"
    );
}

#[test]
fn all_errors_are_reported_not_only_the_first() {
    let text = shipped_text("tvc")
        .replace("speed_mps = 0.3", "speed_mps = 3.0")
        .replace("delta_m = 0.15", "delta_m = 0.0")
        .replace(
            "[[1.8, -0.5], [1.8, 0.0], [1.8, 0.5]]",
            "[[1.8, -0.5], [1.8, 0.0], [1.8, 5.0]]",
        );
    let errs = parse_with_fleet(&text, &fleet_text()).unwrap_err();
    let paths: Vec<String> = errs.errors().iter().map(|e| e.path.to_string()).collect();
    assert_eq!(
        paths,
        ["tvc.speed_mps", "tvc.delta_m", "teams[0].goals_m[2]"]
    );
}

#[test]
fn defaults_fill_what_a_scenario_leaves_out() {
    let s = parse_with_fleet(&shipped_text("tvc"), &fleet_text()).unwrap();
    let r = s.radio();
    assert_eq!(
        (
            r.setpoint_rate_hz,
            r.external_pose_rate_hz,
            r.pose_repeats,
            r.command_repeats
        ),
        (100.0, 100.0, 1, 15)
    );
    let sf = s.safety();
    assert_eq!(
        (
            sf.mocap_stale_s,
            sf.link_loss_s,
            sf.mocap_rate_min_hz,
            sf.ack_rate_min
        ),
        (0.1, 0.5, 80.0, 0.9)
    );
    assert_eq!(s.geofence().max_m, [2.3, 2.3, 1.8]);
    assert_eq!(s.planner(), &config::Planner::Flow);
}

/// Parses `tests/broken/NAME.toml` as `tests/broken/NAME.toml`, resolving its fleet file
/// relative to it, and returns all errors.
fn broken(name: &str) -> config::ConfigErrors {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/broken");
    let text = std::fs::read_to_string(dir.join(format!("{name}.toml"))).unwrap();
    let mut resolve = |rel: &str| {
        let text = std::fs::read_to_string(dir.join(rel)).map_err(|e| e.to_string())?;
        Ok(FleetSource {
            name: "config/fleet.toml".into(),
            text,
        })
    };
    match config::parse_scenario(&text, &format!("tests/broken/{name}.toml"), &mut resolve) {
        Ok(_) => panic!("{name} validated"),
        Err(e) => e,
    }
}

/// Every error of a broken file, exactly; the first one of the given kind.
fn expect_errors(name: &str, kind: ErrorKind, expected: &[&str]) {
    let errs = broken(name);
    let got: Vec<String> = errs.errors().iter().map(ToString::to_string).collect();
    assert_eq!(got, expected, "{name}");
    assert_eq!(errs.errors()[0].kind, kind, "{name}");
}

#[test]
fn every_broken_file_has_a_test() {
    let src = include_str!("config.rs");
    for e in std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/broken")).unwrap()
    {
        let p = e.unwrap().path();
        let name = p.file_stem().unwrap().to_str().unwrap().to_owned();
        assert!(
            src.contains(&format!("fn broken_{name}()")),
            "tests/broken/{name}.toml has no test"
        );
    }
}

#[test]
fn broken_event_after_end() {
    expect_errors(
        "event_after_end",
        ErrorKind::OutOfRange,
        &[
            "tests/broken/event_after_end.toml:35:7: timeline.events[0].t_s: event after the end of the mission (given: 45 s; allowed: 0 <= t_s <= duration_s = 30 s)",
        ],
    );
}
#[test]
fn broken_event_unknown_agent() {
    expect_errors(
        "event_unknown_agent",
        ErrorKind::UnknownName,
        &[
            "tests/broken/event_unknown_agent.toml:36:9: timeline.events[0].agent: event for an agent not flying in this scenario (given: \"cf7\"; allowed: a team member: cf1, cf2, cf3)",
        ],
    );
}
#[test]
fn broken_exclusion_below_bound() {
    expect_errors(
        "exclusion_below_bound",
        ErrorKind::Combination,
        &[
            "tests/broken/exclusion_below_bound.toml:32:22: sncf.exclusion_radius_m: exclusion radius below the separation bound (given: 0.2 m; allowed: >= 2(eta+mu) = 0.240 m)",
        ],
    );
}
#[test]
fn broken_goal_outside_arena() {
    expect_errors(
        "goal_outside_arena",
        ErrorKind::Outside,
        &[
            "tests/broken/goal_outside_arena.toml:27:37: teams[0].goals_m[2]: goal outside the arena (given: [3.0, 0.5]; allowed: inside the geofence: x in [-2.3, 2.3] m, y in [-2.3, 2.3] m)",
        ],
    );
}
#[test]
fn broken_goal_outside_geofence() {
    expect_errors(
        "goal_outside_geofence",
        ErrorKind::Outside,
        &[
            "tests/broken/goal_outside_geofence.toml:27:25: teams[0].goals_m[1]: goal outside the geofence (given: [2.4, 0.0]; allowed: inside the geofence: x in [-2.3, 2.3] m, y in [-2.3, 2.3] m)",
        ],
    );
}
#[test]
fn broken_goal_upstream() {
    expect_errors(
        "goal_upstream",
        ErrorKind::Unreachable,
        &[
            "tests/broken/goal_upstream.toml:27:25: teams[0].goals_m[1]: goal not downstream of cf2's start along the constant SNCF heading (given: [-2.2, 1.0] from start [-2.0, 0.0]; allowed: a goal ahead of the start along sncf.heading_deg)",
        ],
    );
}
#[test]
fn broken_member_in_two_teams() {
    expect_errors(
        "member_in_two_teams",
        ErrorKind::Duplicate,
        &[
            "tests/broken/member_in_two_teams.toml:31:19: teams[1].members[1]: Crazyflie in two teams (given: \"cf2\"; allowed: each Crazyflie in one team (already teams[0].members[1]))",
        ],
    );
}
#[test]
fn broken_mode_section_mismatch() {
    expect_errors(
        "mode_section_mismatch",
        ErrorKind::Combination,
        &[
            "tests/broken/mode_section_mismatch.toml:39:1: tvc: [tvc] parameters given but mode is `sncf` (given: [tvc]; allowed: only [sncf] (remove [tvc] or set mode = \"tvc\"))",
        ],
    );
}
#[test]
fn broken_negative_speed() {
    expect_errors(
        "negative_speed",
        ErrorKind::OutOfRange,
        &[
            "tests/broken/negative_speed.toml:30:13: sncf.speed_mps: must be positive (given: -0.2 m/s; allowed: a number > 0 (m/s))",
        ],
    );
}
#[test]
fn broken_orca_without_parameters() {
    expect_errors(
        "orca_without_parameters",
        ErrorKind::MissingKey,
        &[
            "tests/broken/orca_without_parameters.toml:6:11: planner: planner `orca` needs its [orca] section (given: nothing; allowed: an [orca] table (see docs/scenarios.md))",
        ],
    );
}
#[test]
fn broken_overlapping_starts() {
    expect_errors(
        "overlapping_starts",
        ErrorKind::Overlap,
        &[
            "tests/broken/overlapping_starts.toml:26:40: teams[0].starts_m[2]: starts too close: 0.100 m from teams[0].starts_m[1] at [-2.0, 0.0] (given: [-2.0, 0.1]; allowed: at least 2(eta+mu) + 2 layer_margin_m = 0.340 m from every other start)",
        ],
    );
}
#[test]
fn broken_radio_over_budget() {
    expect_errors(
        "radio_over_budget",
        ErrorKind::RadioBudget,
        &[
            "tests/broken/radio_over_budget.toml:85:1: radio.dongles[0]: dongle \"0\" over budget for 6 Crazyflies (600 setpoints, 0 polls, 100 broadcast, 700 address switches per second) (given: 1400 transfers/s needed; allowed: at most 1000 transfers/s: spread the Crazyflies over more dongles, lower setpoint_rate_hz, or use Crazyradio 2.0 inline mode)",
        ],
    );
}
#[test]
fn broken_sole_goal_other_channel() {
    expect_errors(
        "sole_goal_other_channel",
        ErrorKind::Unreachable,
        &[
            "tests/broken/sole_goal_other_channel.toml:22:12: teams[0].goals_m[0]: SOLE agents keep their channel and fly along +x: cf1 starts in channel N_0 (given: goal [2.1, 1.5] in channel N_1; allowed: a goal in channel N_0 with x > -2.2 m)",
        ],
    );
}
#[test]
fn broken_sole_obstacle_outside() {
    expect_errors(
        "sole_obstacle_outside",
        ErrorKind::Outside,
        &[
            "tests/broken/sole_obstacle_outside.toml:32:13: sole.rows[0].diamonds[0]: obstacle outside the arena (given: footprint x in [2.150, 2.650] m, y in [-0.250, 0.250] m; allowed: x in [-2.5, 2.5] m, y in [-2.5, 2.5] m)",
        ],
    );
}
#[test]
fn broken_sole_pinched_channel() {
    expect_errors(
        "sole_pinched_channel",
        ErrorKind::PinchedChannel,
        &[
            "tests/broken/sole_pinched_channel.toml:32:15: sole.rows[0].rectangles[0]: obstacle spanning the channel: channel N_0 (y from -2.5 to 0 m) pinched at x = -0.750 m (given: 0.100 m left free; allowed: at least 2(eta+mu) = 0.240 m free across the channel)",
            "tests/broken/sole_pinched_channel.toml:32:15: sole.rows[0].rectangles[0]: obstacle spanning the channel: channel N_1 (y from 0 to 2.5 m) pinched at x = -0.750 m (given: 0.100 m left free; allowed: at least 2(eta+mu) = 0.240 m free across the channel)",
        ],
    );
}
#[test]
fn broken_sole_scripted_failure() {
    expect_errors(
        "sole_scripted_failure",
        ErrorKind::Combination,
        &[
            "tests/broken/sole_scripted_failure.toml:34:1: timeline.events[0]: scripted failures need an analytic mode: the SOLE grid cannot wrap a new singular agent (given: kind = \"land\" in mode `sole`; allowed: no [[timeline.events]] in sole; use sncf, tvnc or tvc)",
        ],
    );
}
#[test]
fn broken_syntax_error() {
    expect_errors(
        "syntax_error",
        ErrorKind::Syntax,
        &[
            "tests/broken/syntax_error.toml:20:8: (document): unclosed table, expected `]` (given: text that is not valid TOML here; allowed: TOML 1.0)",
        ],
    );
}
#[test]
fn broken_tvc_single_team() {
    expect_errors(
        "tvc_single_team",
        ErrorKind::Combination,
        &[
            "tests/broken/tvc_single_team.toml:23:1: teams: teams do not fit mode `tvc` (given: 1 cooperative and 0 non-cooperative teams; allowed: at least 2 cooperative and 0 non-cooperative for `tvc`)",
        ],
    );
}
#[test]
fn broken_unit_in_value() {
    expect_errors(
        "unit_in_value",
        ErrorKind::WrongType,
        &[
            "tests/broken/unit_in_value.toml:32:22: sncf.exclusion_radius_m: wrong type: numbers carry no unit, the unit is in the key's name (given: string \"40 cm\"; allowed: a number)",
        ],
    );
}
#[test]
fn broken_unknown_key() {
    expect_errors(
        "unknown_key",
        ErrorKind::UnknownKey,
        &[
            "tests/broken/unknown_key.toml:44:1: safety.colour: unknown key (given: `colour`; allowed: `eta_m`, `mu_m`, `speed_limit_mps`, `min_separation_m`, `mocap_stale_s`, `link_loss_s`, `tracking_error_limit_m`, `mocap_rate_min_hz`, `mocap_rate_max_hz`, `ack_rate_min`, `unicast_latency_max_s`, `on_failure`, `on_battery_warning`, `separation_layer`, `layer_gamma_per_s`, `layer_margin_m`, `layer_respace`)",
        ],
    );
}
#[test]
fn broken_unknown_member() {
    expect_errors(
        "unknown_member",
        ErrorKind::UnknownName,
        &[
            "tests/broken/unknown_member.toml:25:26: teams[0].members[2]: unknown Crazyflie (not in config/fleet.toml) (given: \"cf99\"; allowed: one of: cf1, cf2, cf3, cf4, cf5, cf6, cf7, cf8, cf9, cf10, cf11, cf12)",
        ],
    );
}
#[test]
fn broken_wrong_type() {
    expect_errors(
        "wrong_type",
        ErrorKind::WrongType,
        &[
            "tests/broken/wrong_type.toml:39:9: tvc.n_tau: wrong type (given: floating point `3.5`; allowed: a non-negative integer)",
        ],
    );
}
#[test]
fn broken_wrong_unit() {
    expect_errors(
        "wrong_unit",
        ErrorKind::WrongUnit,
        &[
            "tests/broken/wrong_unit.toml:30:1: sncf.speed_kmh: wrong unit: this key is `speed_mps`, in the unit its suffix names (given: `speed_kmh`; allowed: `speed_mps`)",
        ],
    );
}
#[test]
fn broken_zero_duration() {
    expect_errors(
        "zero_duration",
        ErrorKind::OutOfRange,
        &[
            "tests/broken/zero_duration.toml:4:14: duration_s: must be positive (given: 0 s; allowed: a number > 0 (s))",
        ],
    );
}

/// A small valid scenario with an inline fleet, used as a seed for mutations.
const INLINE: &str = r#"
duration_s = 20.0
mode = "sncf"
arena = { x_m = [-2.5, 2.5], y_m = [-2.5, 2.5], z_m = [0.0, 2.0] }
flight = { altitude_m = 1.0 }
sncf = { speed_mps = 0.3, heading_deg = 0.0, exclusion_radius_m = 0.4 }
safety = { eta_m = 0.05, mu_m = 0.07, speed_limit_mps = 1.0, min_separation_m = 0.15 }

[fleet.types.cf21]
battery_warning_v = 3.8
battery_critical_v = 3.7

[[fleet.crazyflies]]
id = "cf1"
uri = "radio://0/80/2M/E7E7E7E701"
initial_position_m = [-2.0, 0.0, 0.0]
type = "cf21"

[[fleet.crazyflies]]
id = "cf2"
uri = "udp://127.0.0.1:19851"
initial_position_m = [-2.0, 0.5, 0.0]
type = "cf21"

[[teams]]
name = "t"
members = ["cf1", "cf2"]
goals_m = [[2.0, 0.0], [2.0, 0.5]]

[[timeline.events]]
t_s = 4.0
agent = "cf2"
kind = "crash"
"#;

#[test]
fn inline_fleet_scenario_validates() {
    let mut none = |_: &str| Err("no files".to_owned());
    let s =
        config::parse_scenario(INLINE, "inline.toml", &mut none).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.name(), "inline");
    assert_eq!(s.fleet().file(), "inline.toml");
    // Only the radio agent loads a dongle; the UDP one does not.
    assert_eq!(s.radio().budget.len(), 1);
    assert_eq!(s.radio().budget[0].agents, 1);
}

proptest! {
    #[test]
    fn arbitrary_text_never_panics(text in "\\PC*") {
        let mut none = |_: &str| Err("no files".to_owned());
        let _ = config::parse_scenario(&text, "p.toml", &mut none);
        let _ = config::parse_fleet(&text, "p.toml");
    }

    #[test]
    fn mutated_scenarios_never_panic_and_errors_point_inside_the_file(
        cut in 0..INLINE.len(),
        insert in "[ -~\n]{0,12}",
        num in prop::num::f64::ANY,
    ) {
        let mut text = INLINE.to_owned();
        let at = (0..=cut).rev().find(|&i| text.is_char_boundary(i)).unwrap_or(0);
        text.insert_str(at, &insert);
        let text = text.replacen("0.3", &format!("{num:?}"), 1);
        let mut none = |_: &str| Err("no files".to_owned());
        if let Err(errs) = config::parse_scenario(&text, "m.toml", &mut none) {
            let lines = text.lines().count() + 1;
            for e in errs.errors() {
                prop_assert!(e.line >= 1 && e.line <= lines, "{e}");
                prop_assert!(e.column >= 1, "{e}");
            }
        }
    }

    #[test]
    fn valid_toml_of_any_shape_never_panics(value in toml_value(3)) {
        let text = match &value {
            toml::Value::Table(t) => toml::to_string(t).unwrap_or_default(),
            _ => String::new(),
        };
        let mut none = |_: &str| Err("no files".to_owned());
        let _ = config::parse_scenario(&text, "v.toml", &mut none);
        let _ = config::parse_fleet(&text, "v.toml");
    }
}

/// TOML values using the schema's own key names, so that generated documents get past the
/// first unknown key and reach deeper validation.
fn toml_value(depth: u32) -> impl Strategy<Value = toml::Value> {
    const KEYS: &[&str] = &[
        "duration_s",
        "mode",
        "fleet",
        "file",
        "arena",
        "x_m",
        "y_m",
        "z_m",
        "flight",
        "altitude_m",
        "teams",
        "name",
        "members",
        "goals_m",
        "starts_m",
        "sncf",
        "speed_mps",
        "heading_deg",
        "exclusion_radius_m",
        "safety",
        "eta_m",
        "mu_m",
        "timeline",
        "events",
        "t_s",
        "agent",
        "kind",
        "sole",
        "rows",
        "rectangles",
        "radio",
        "dongles",
        "crazyflies",
        "types",
        "id",
        "uri",
    ];
    let leaf = prop_oneof![
        any::<f64>().prop_map(toml::Value::Float),
        any::<i64>().prop_map(toml::Value::Integer),
        any::<bool>().prop_map(toml::Value::Boolean),
        prop::sample::select(vec![
            "sncf",
            "tvc",
            "sole",
            "flow",
            "cf1",
            "radio://0/80",
            "hover"
        ])
        .prop_map(|s| toml::Value::String(s.to_owned())),
    ];
    leaf.prop_recursive(depth, 48, 6, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(toml::Value::Array),
            prop::collection::btree_map(prop::sample::select(KEYS), inner, 0..6).prop_map(|m| {
                toml::Value::Table(m.into_iter().map(|(k, v)| (k.to_owned(), v)).collect())
            }),
        ]
    })
}

/// One mutation of a shipped scenario and the error it must cause.
struct Case {
    scenario: &'static str,
    from: &'static str,
    to: &'static str,
    path: &'static str,
    kind: ErrorKind,
}

#[test]
fn each_check_fires_on_its_own_mistake() {
    use ErrorKind::*;
    let cases = [
        Case {
            scenario: "sole",
            from: "{ x_m = -1.2, width_m = 0.5, height_m = 0.4 }",
            to: "{ x_m = -1.2, width_m = 0.5, height_m = 0.4, colour = 1 }",
            path: "sole.rows[0].rectangles[0].colour",
            kind: UnknownKey,
        },
        Case {
            scenario: "sole",
            from: "{ x_m = -1.2, width_m = 0.5, height_m = 0.4 }",
            to: "{ x_m = -1.2, width_cm = 50, height_m = 0.4 }",
            path: "sole.rows[0].rectangles[0].width_cm",
            kind: WrongUnit,
        },
        Case {
            scenario: "tvnc",
            from: "kind = \"crazyradio_pa\"",
            to: "kind = \"crazyradio3\"",
            path: "radio.dongles[0].kind",
            kind: WrongType,
        },
        Case {
            scenario: "sncf",
            from: "mocap_stale_s = 0.1",
            to: "mocap_stale_s = 0.005",
            path: "safety.mocap_stale_s",
            kind: Combination,
        },
        Case {
            scenario: "sncf",
            from: "duration_s = 40.0",
            to: "duration_s = 4000.0",
            path: "duration_s",
            kind: OutOfRange,
        },
        Case {
            scenario: "sncf",
            from: "[geofence]\nx_m = [-2.3, 2.3]",
            to: "[geofence]\nx_m = [-2.3, 2.7]",
            path: "geofence",
            kind: Outside,
        },
        Case {
            scenario: "sncf",
            from: "altitude_m = 1.0",
            to: "altitude_m = 1.9",
            path: "flight.altitude_m",
            kind: Outside,
        },
        Case {
            scenario: "sncf",
            from: "x_m = [-2.5, 2.5]",
            to: "x_m = [2.5, -2.5]",
            path: "arena.x_m",
            kind: OutOfRange,
        },
        Case {
            scenario: "sncf",
            from: "min_separation_m = 0.15",
            to: "min_separation_m = 0.1",
            path: "safety.min_separation_m",
            kind: Combination,
        },
        Case {
            scenario: "sncf",
            from: "link_loss_s = 0.5",
            to: "link_loss_s = 2.5",
            path: "safety.link_loss_s",
            kind: OutOfRange,
        },
        Case {
            scenario: "sncf",
            from: "tracking_error_limit_m = 0.15",
            to: "tracking_error_limit_m = 0.01",
            path: "safety.tracking_error_limit_m",
            kind: Combination,
        },
        Case {
            scenario: "sncf",
            from: "speed_mps = 0.15",
            to: "speed_mps = 1.5",
            path: "sncf.speed_mps",
            kind: Combination,
        },
        Case {
            scenario: "sncf",
            from: "setpoint_rate_hz = 100.0",
            to: "setpoint_rate_hz = 1.0",
            path: "radio.setpoint_rate_hz",
            kind: OutOfRange,
        },
        Case {
            scenario: "sncf",
            from: "dongle = \"1\"\nkind = \"crazyradio_pa\"",
            to: "dongle = \"1\"\nkind = \"crazyradio_pa\"\ninline_mode = true",
            path: "radio.dongles[1].inline_mode",
            kind: Combination,
        },
        Case {
            scenario: "sncf",
            from: "[[radio.dongles]]\ndongle = \"1\"\nkind = \"crazyradio_pa\"\n",
            to: "",
            path: "radio.dongles",
            kind: UnknownName,
        },
        Case {
            scenario: "sncf",
            from: "packet_loss_ratio = 0.02",
            to: "packet_loss_ratio = 1.0",
            path: "simulation.packet_loss_ratio",
            kind: OutOfRange,
        },
        Case {
            scenario: "sncf",
            from: "agent = \"cf5\"",
            to: "agent = \"cf4\"",
            path: "timeline.events[1].agent",
            kind: Duplicate,
        },
        Case {
            scenario: "sncf",
            from: "goals_m = [[2.2, 0.01], [1.6, 0.19],",
            to: "goals_m = [[2.2, 0.01],",
            path: "teams[0].goals_m",
            kind: OutOfRange,
        },
        Case {
            scenario: "sncf",
            from: "name = \"healthy\"",
            to: "name = \"healthy\"\nrole = \"noncooperative\"",
            path: "teams[0].goals_m",
            kind: Combination,
        },
        Case {
            scenario: "tvnc",
            from: "[[timeline.paths]]\nagent = \"cf6\"",
            to: "[[timeline.paths]]\nagent = \"cf3\"",
            path: "timeline.paths[2].agent",
            kind: Combination,
        },
        Case {
            scenario: "tvnc",
            from: "waypoints_m = [[1.2, -2.0]]",
            to: "waypoints_m = [[1.2, -2.4]]",
            path: "timeline.paths[2].waypoints_m[0]",
            kind: Outside,
        },
        Case {
            scenario: "tvnc",
            from: "role = \"noncooperative\"\n",
            to: "",
            path: "teams[1]",
            kind: MissingKey,
        },
        Case {
            scenario: "tvnc",
            from: "agent = \"cf4\"",
            to: "agent = \"cf5\"",
            path: "timeline.paths[1].agent",
            kind: Duplicate,
        },
        Case {
            scenario: "tvc",
            from: "n_tau = 3\n",
            to: "n_tau = 0\n",
            path: "tvc.n_tau",
            kind: OutOfRange,
        },
        Case {
            scenario: "tvc",
            from: "name = \"east\"",
            to: "name = \"west\"",
            path: "teams[1].name",
            kind: Duplicate,
        },
        Case {
            scenario: "sole",
            from: "y_m = 1.10",
            to: "y_m = -1.50",
            path: "sole.rows[2].y_m",
            kind: OutOfRange,
        },
        Case {
            scenario: "sole",
            from: "[-2.2, 0.45]",
            to: "[-1.0, 0.9]",
            path: "teams[0].starts_m[2]",
            kind: Outside,
        },
        Case {
            scenario: "sole",
            from: "nodes_across = 21",
            to: "nodes_across = 2",
            path: "sole.nodes_across",
            kind: OutOfRange,
        },
        Case {
            scenario: "sole_hard",
            from: "[[0.85, -0.6], [1.25, -0.6], [1.05, -0.3]]",
            to: "[[0.85, -0.6], [1.25, -0.3], [1.25, -0.6], [0.85, -0.3]]",
            path: "sole.rows[1].polygons[0].vertices_m",
            kind: OutOfRange,
        },
        Case {
            scenario: "sole_hard",
            from: "[[0.85, -0.6], [1.25, -0.6], [1.05, -0.3]]",
            to: "[[0.85, -0.6], [1.25, -0.6], [1.05, 0.0]]",
            path: "sole.rows[1].polygons[0].vertices_m",
            kind: OutOfRange,
        },
        Case {
            scenario: "sole",
            from: "mode = \"sole\"",
            to: "mode = \"sole\"\nplanner = \"flow\"\n[orca]\nspeed_mps = 0.2\ntime_horizon_s = 2.0\nneighbor_distance_m = 1.0\nmax_neighbors = 5\n",
            path: "orca",
            kind: Combination,
        },
        Case {
            scenario: "sole",
            from: "[fleet]\nfile = \"../config/fleet.toml\"",
            to: "[fleet]\nfile = \"../config/fleet.toml\"\ncrazyflies = []",
            path: "fleet",
            kind: Combination,
        },
    ];
    let fleet = fleet_text();
    for c in &cases {
        let text = shipped_text(c.scenario);
        assert!(
            text.contains(c.from),
            "{}: `{}` not found",
            c.scenario,
            c.from
        );
        let errs = parse_with_fleet(&text.replacen(c.from, c.to, 1), &fleet)
            .err()
            .unwrap_or_else(|| panic!("{} with `{}` validated", c.scenario, c.to));
        let first = &errs.errors()[0];
        assert_eq!(
            (first.path.to_string().as_str(), first.kind),
            (c.path, c.kind),
            "{}: `{}`\n{errs}",
            c.scenario,
            c.to
        );
    }
}

#[test]
fn the_reference_examples_parse() {
    let doc = std::fs::read_to_string(root().join("docs/scenarios.md")).unwrap();
    let blocks: Vec<&str> = doc
        .split("```toml\n")
        .skip(1)
        .filter_map(|b| b.split("```").next())
        .collect();
    let fleet = blocks.first().copied().unwrap_or("");
    let f = config::parse_fleet(fleet, "docs").unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(f.crazyflies().len(), 1);
    // The SOLE row example, inside the shipped SOLE scenario in place of its first row.
    let row = blocks.get(1).copied().unwrap_or("");
    let text = shipped_text("sole");
    let start = text.find("# O_1").unwrap();
    let end = text.find("# O_2").unwrap();
    let s = parse_with_fleet(
        &format!("{}{row}\n{}", &text[..start], &text[end..]),
        &fleet_text(),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let Mode::Sole(m) = s.mode() else {
        panic!("sole")
    };
    assert_eq!(m.rows[0].obstacles.len(), 4);
}

#[test]
fn params_table_takes_quoted_dotted_and_grouped_names() {
    let text = shipped_text("sncf")
        + "\n[params]\noverride = true\n\"stabilizer.estimator\" = 2\nposCtlPid.xyVelMax = 0.5\n\n\
           [params.hlCommander]\nvtoff = 0.3\n";
    let s = parse_with_fleet(&text, &fleet_text()).unwrap();
    assert_eq!(
        s.params(),
        &[
            ("hlCommander.vtoff".to_string(), 0.3),
            ("posCtlPid.xyVelMax".to_string(), 0.5),
            ("stabilizer.estimator".to_string(), 2.0),
        ]
    );
    assert!(
        parse_with_fleet(&shipped_text("sncf"), &fleet_text())
            .unwrap()
            .params()
            .is_empty()
    );
}

#[test]
fn params_table_rejects_names_that_are_not_group_dot_name() {
    let text = shipped_text("sncf") + "\n[params]\n\"estimator\" = 2\n\"a.b.c\" = 1\n";
    let err = parse_with_fleet(&text, &fleet_text())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("params.estimator: not a parameter name"),
        "{err}"
    );
    assert!(
        err.contains("not a parameter name (given: \"a.b.c\""),
        "{err}"
    );
}

#[test]
fn missing_allowed_leaves_someone_to_fly() {
    let s = parse_with_fleet(&shipped_text("sncf"), &fleet_text()).unwrap();
    assert_eq!(s.flight().missing_allowed, 0);
    let text = shipped_text("sncf").replace(
        "goal_tolerance_m = 0.1",
        "goal_tolerance_m = 0.1\nmissing_allowed = 2",
    );
    let s = parse_with_fleet(&text, &fleet_text()).unwrap();
    assert_eq!(s.flight().missing_allowed, 2);
    let text = shipped_text("sncf").replace(
        "goal_tolerance_m = 0.1",
        "goal_tolerance_m = 0.1\nmissing_allowed = 6",
    );
    let err = parse_with_fleet(&text, &fleet_text())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("flight.missing_allowed: nobody would be left to fly (given: 6 of 6 Crazyflies; allowed: at most 5)"),
        "{err}"
    );
}

#[test]
fn health_keys_have_crazyswarm2_defaults() {
    let s = parse_with_fleet(&shipped_text("tvc"), &fleet_text()).unwrap();
    let sf = s.safety();
    assert_eq!((sf.mocap_rate_min_hz, sf.mocap_rate_max_hz), (80.0, 120.0));
    assert_eq!(sf.unicast_latency_max_s, 0.01);
    let text = shipped_text("tvc").replace(
        "[safety]",
        "[safety]\nmocap_rate_min_hz = 100.0\nmocap_rate_max_hz = 90.0",
    );
    let err = parse_with_fleet(&text, &fleet_text())
        .unwrap_err()
        .to_string();
    assert!(err.contains("healthy mocap rate band is empty"), "{err}");
}

#[test]
fn battery_critical_and_mocap_dropout_are_timeline_kinds() {
    let text = shipped_text("sncf")
        .replacen("kind = \"hover\"", "kind = \"battery_critical\"", 1)
        .replacen(
            "kind = \"hover\"",
            "kind = \"mocap_dropout\"\nduration_s = 1.5",
            1,
        );
    let s = parse_with_fleet(&text, &fleet_text()).unwrap();
    let ev = &s.timeline().events;
    assert_eq!(ev[0].kind, config::FailureKind::BatteryCritical);
    assert_eq!(ev[0].duration_s, None);
    assert_eq!(ev[1].kind, config::FailureKind::MocapDropout);
    assert_eq!(ev[1].duration_s, Some(1.5));
    let text =
        shipped_text("sncf").replacen("kind = \"hover\"", "kind = \"hover\"\nduration_s = 1", 1);
    let err = parse_with_fleet(&text, &fleet_text())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("timeline.events[0].duration_s: only a mocap dropout lasts a given time"),
        "{err}"
    );
}

#[test]
fn mocap_section_names_the_live_source_and_its_transform() {
    let base = shipped_text("sncf");
    let none = parse_with_fleet(&base, &fleet_text()).unwrap();
    assert!(
        none.mocap().is_none(),
        "the shipped scenarios fly dry runs only"
    );

    let ok = format!("{base}\n[mocap]\nsource = \"natnet://10.0.0.2\"\ntransform = \"y-up\"\n");
    let s = parse_with_fleet(&ok, &fleet_text()).unwrap();
    let m = s.mocap().unwrap();
    assert_eq!(m.source, "natnet://10.0.0.2");
    assert_eq!(m.transform, streamline_core::FrameTransform::YUpToZUp);
    let plain = format!("{base}\n[mocap]\nsource = \"vrpn://10.0.0.5:3883\"\n");
    let m = parse_with_fleet(&plain, &fleet_text()).unwrap();
    assert_eq!(
        m.mocap().unwrap().transform,
        streamline_core::FrameTransform::Identity
    );

    let cases = [
        ("source = \"sim\"", "mocap.source", ErrorKind::OutOfRange),
        (
            "source = \"vrpn://\"",
            "mocap.source",
            ErrorKind::OutOfRange,
        ),
        ("transform = \"y-up\"", "mocap", ErrorKind::MissingKey),
        (
            "source = \"vrpn://h\"\ntransform = \"x-up\"",
            "mocap.transform",
            ErrorKind::OutOfRange,
        ),
        (
            "source = \"vrpn://h?frame=y-up\"\ntransform = \"y-up\"",
            "mocap.transform",
            ErrorKind::Combination,
        ),
        (
            "source = \"vrpn://h\"\nrate_hz = 100",
            "mocap.rate_hz",
            ErrorKind::UnknownKey,
        ),
    ];
    for (body, path, kind) in cases {
        let text = format!("{base}\n[mocap]\n{body}\n");
        let errs = parse_with_fleet(&text, &fleet_text()).unwrap_err();
        let e = &errs.errors()[0];
        assert_eq!(
            (e.path.to_string().as_str(), e.kind),
            (path, kind),
            "{body}: {errs}"
        );
    }
}

/// The errors of a fleet file, as `(path, kind)`.
fn fleet_errors(fleet: &str) -> Vec<(String, ErrorKind)> {
    config::parse_fleet(fleet, "fleet.toml")
        .err()
        .map(|e| {
            e.errors()
                .iter()
                .map(|e| (e.path.to_string(), e.kind))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn two_crazyflies_on_one_link_are_refused() {
    // The same URI written twice.
    let fleet = fleet_text().replace("radio://0/80/2M/E7E7E7E702", "radio://0/80/2M/E7E7E7E701");
    assert_eq!(
        fleet_errors(&fleet),
        [("crazyflies[1].uri".to_owned(), ErrorKind::Duplicate)]
    );
    // The same Crazyflie spelt differently, or through another dongle.
    let fleet = fleet_text().replace("radio://0/80/2M/E7E7E7E702", "radio://1/80/2m/e7e7e7e701");
    assert_eq!(
        fleet_errors(&fleet),
        [("crazyflies[1].uri".to_owned(), ErrorKind::Duplicate)]
    );
    let errs = config::parse_fleet(&fleet, "fleet.toml")
        .unwrap_err()
        .to_string();
    assert!(
        errs.contains("crazyflies[0] uses \"radio://0/80/2M/E7E7E7E701\""),
        "{errs}"
    );
    // Two UDP links to one simulator port.
    let fleet = fleet_text()
        .replace("radio://0/80/2M/E7E7E7E701", "udp://127.0.0.1:19860")
        .replace("radio://0/80/2M/E7E7E7E702", "udp://127.0.0.1:19860");
    assert_eq!(
        fleet_errors(&fleet),
        [("crazyflies[1].uri".to_owned(), ErrorKind::Duplicate)]
    );
    // And one rigid body for two Crazyflies.
    let fleet = fleet_text().replace("rigid_body = \"cf2\"", "rigid_body = \"cf1\"");
    assert_eq!(
        fleet_errors(&fleet),
        [("crazyflies[1].rigid_body".to_owned(), ErrorKind::Duplicate)]
    );
}

#[test]
fn two_agents_with_one_packed_pose_id_are_refused() {
    // cf4 on another dongle and channel, but its address ends in 01 like cf1's: every pose
    // broadcast would tell both the same position.
    let fleet = fleet_text().replace("E7E7E7E704", "E7E7E7E801");
    let errs = parse_with_fleet(&shipped_text("sncf"), &fleet).unwrap_err();
    let e = &errs.errors()[0];
    assert_eq!(e.kind, ErrorKind::Duplicate, "{errs}");
    assert_eq!(e.file, "s.toml");
    assert!(e.path.to_string().starts_with("teams[0].members["), "{e}");
    assert!(
        e.message
            .contains("cf1 and cf4 would share packed external-pose id 1"),
        "{e}"
    );
    // Not flying together, they may share it: the fleet itself is fine.
    assert!(config::parse_fleet(&fleet, "fleet.toml").is_ok());
    // A udp:// agent takes its position + 1: first in the scenario, it is id 1, as is cf2 here.
    let fleet = fleet_text()
        .replace("radio://0/80/2M/E7E7E7E701", "udp://127.0.0.1:19850")
        .replace("E7E7E7E702", "E7E7E7E701");
    let errs = parse_with_fleet(&shipped_text("sncf"), &fleet).unwrap_err();
    assert!(
        errs.to_string()
            .contains("would share packed external-pose id 1"),
        "{errs}"
    );
    // The shipped fleet: ids from the addresses, in agent order.
    let s = parse_with_fleet(&shipped_text("sncf"), &fleet_text()).unwrap();
    let want: Vec<u8> = s
        .agents()
        .iter()
        .map(|a| a.id.trim_start_matches("cf").parse().unwrap())
        .collect();
    assert_eq!(s.packed_ids(), want);
}

#[test]
fn uris_are_parsed_with_the_radio_grammar() {
    for (bad, says) in [
        (
            "radio://0/200/2M/E7E7E7E702",
            "channel 200 is out of range 0..=125",
        ),
        (
            "radio://0/80/3M/E7E7E7E702",
            "data rate '3M' is not one of 250K, 1M, 2M",
        ),
        (
            "radio://0/80/2M/ZZZZ",
            "address 'ZZZZ' is not 1 to 10 hexadecimal digits",
        ),
        ("udp://h:99999", "port 99999 is out of range 1..=65535"),
        (
            "radio://0/80/2M/E7E7E7E702?ackfilter=1",
            "unknown option 'ackfilter'",
        ),
    ] {
        let fleet = fleet_text().replace("radio://0/80/2M/E7E7E7E702", bad);
        let errs = parse_with_fleet(&shipped_text("sncf"), &fleet).unwrap_err();
        let e = &errs.errors()[0];
        assert_eq!(
            (e.file.as_str(), e.path.to_string().as_str(), e.kind),
            (
                "config/fleet.toml",
                "crazyflies[1].uri",
                ErrorKind::OutOfRange
            ),
            "{bad}: {errs}"
        );
        assert_eq!(e.line, fleet_line(&fleet, bad, 1), "{bad}");
        let shown = e.to_string();
        assert!(
            shown.starts_with(&format!("config/fleet.toml:{}:", e.line))
                && shown.contains(": crazyflies[1].uri: not a Crazyflie URI: ")
                && shown.contains(says),
            "{bad}: {shown}"
        );
    }
}

/// A scenario of `n` agents over UDP (inline fleet, a line of starts), for the size limits.
fn many_agents(n: usize) -> String {
    let mut s = String::from(
        "duration_s = 30.0\nmode = \"sncf\"\n\n[arena]\nx_m = [-50.0, 50.0]\ny_m = [-50.0, 50.0]\nz_m = [0.0, 2.5]\n\n\
         [flight]\naltitude_m = 1.0\n\n[sncf]\nspeed_mps = 0.3\nheading_deg = 0.0\nexclusion_radius_m = 0.4\n\n\
         [safety]\neta_m = 0.02\nmu_m = 0.1\nspeed_limit_mps = 1.0\nmin_separation_m = 0.2\n\n\
         [fleet.types.cf21]\nbattery_warning_v = 3.8\nbattery_critical_v = 3.7\n",
    );
    let mut members = Vec::new();
    let mut goals = Vec::new();
    for k in 0..n {
        let (x, y) = (
            -45.0 + 0.5 * (k / 100) as f64,
            -45.0 + 0.5 * (k % 100) as f64,
        );
        s += &format!(
            "\n[[fleet.crazyflies]]\nid = \"cf{k}\"\nuri = \"udp://127.0.0.1:{}\"\ninitial_position_m = [{x}, {y}, 0.0]\ntype = \"cf21\"\n",
            20000 + k
        );
        members.push(format!("\"cf{k}\""));
        goals.push(format!("[{}, {y}]", x + 5.0));
    }
    s += &format!(
        "\n[[teams]]\nname = \"all\"\nmembers = [{}]\ngoals_m = [{}]\n",
        members.join(", "),
        goals.join(", ")
    );
    s
}

#[test]
fn more_agents_than_packed_pose_ids_are_refused_quickly() {
    let text = many_agents(10_000);
    let mut resolve = |_: &str| Err("inline".to_string());
    let errs = config::parse_scenario(&text, "big.toml", &mut resolve).unwrap_err();
    let e = &errs.errors()[0];
    assert_eq!(
        (e.path.to_string().as_str(), e.kind),
        ("teams", ErrorKind::OutOfRange),
        "{e}"
    );
    assert!(e.to_string().contains("10000 team members"), "{e}");
    assert!(e.to_string().contains("at most 256 Crazyflies"), "{e}");
    // udp:// agents take ids 1..=254 by position (what `sim serve` gives them): 254 fit, the
    // 255th has none left.
    let mut resolve = |_: &str| Err("inline".to_string());
    let s = config::parse_scenario(&many_agents(254), "ok.toml", &mut resolve)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.packed_ids().last(), Some(&254));
    let errs = config::parse_scenario(&many_agents(255), "big.toml", &mut resolve).unwrap_err();
    assert!(
        errs.to_string()
            .contains("no packed external-pose id left for cf254"),
        "{errs}"
    );
}

#[test]
fn fixed_size_arrays_have_exact_lengths() {
    let sncf = shipped_text("sncf");
    let goal = sncf
        .lines()
        .find_map(|l| l.trim_start().strip_prefix("goals_m = [[").map(|_| l))
        .unwrap()
        .to_owned();
    let first_goal = goal
        .split_once("[[")
        .and_then(|(_, r)| r.split_once(']'))
        .map(|(g, _)| g.to_owned())
        .unwrap();
    for (from, to, path, given) in [
        (
            "x_m = [-2.5, 2.5]",
            "x_m = [-2.5, 2.5, 99]",
            "arena.x_m",
            "3 elements",
        ),
        (
            "x_m = [-2.5, 2.5]",
            "x_m = [-2.5]",
            "arena.x_m",
            "1 elements",
        ),
        (
            first_goal.as_str(),
            &format!("{first_goal}, \"junk\""),
            "teams[0].goals_m[0]",
            "3 elements",
        ),
    ] {
        assert!(sncf.contains(from), "{from}");
        let errs = parse_with_fleet(&sncf.replacen(from, to, 1), &fleet_text()).unwrap_err();
        let e = &errs.errors()[0];
        assert_eq!(
            (e.path.to_string().as_str(), e.kind, e.given.as_str()),
            (path, ErrorKind::WrongType, given),
            "{to}: {errs}"
        );
        assert_eq!(e.allowed, "exactly 2 numbers", "{e}");
        assert_eq!(e.message, "wrong number of elements", "{e}");
    }
    let fleet = fleet_text().replacen(
        "initial_position_m = [-2.0, -1.8, 0.0]",
        "initial_position_m = [-2.0, -1.8, 0.0, 1.0]",
        1,
    );
    let errs = config::parse_fleet(&fleet, "fleet.toml").unwrap_err();
    let e = &errs.errors()[0];
    assert_eq!(
        (
            e.path.to_string().as_str(),
            e.allowed.as_str(),
            e.given.as_str()
        ),
        (
            "crazyflies[0].initial_position_m",
            "exactly 3 numbers",
            "4 elements"
        ),
        "{errs}"
    );
    assert_eq!(e.line, fleet_line(&fleet, "1.8, 0.0, 1.0]", 1));
}

#[test]
fn non_convex_polygons_are_refused_where_they_are_written() {
    let text = shipped_text("sole_hard");
    let from = "[[0.85, -0.6], [1.25, -0.6], [1.05, -0.3]]";
    // A dart: simple (no edges cross) but dented at its second vertex.
    let to = "[[0.85, -0.6], [1.05, -0.5], [1.25, -0.6], [1.05, -0.3]]";
    assert!(text.contains(from));
    let bad = text.replacen(from, to, 1);
    let errs = parse_with_fleet(&bad, &fleet_text()).unwrap_err();
    let e = &errs.errors()[0];
    assert_eq!(
        (e.path.to_string().as_str(), e.kind),
        ("sole.rows[1].polygons[0].vertices_m", ErrorKind::OutOfRange),
        "{errs}"
    );
    assert!(e.message.contains("polygon is not convex"), "{e}");
    assert_eq!(e.line, fleet_line(&bad, to, 1), "{e}");
    // The same polygon in the planner's own winding, and the planner's verdict on it.
    use streamline_flow::sole::{Point, obstacles::check_polygon};
    let dart =
        [(0.85, -0.6), (1.05, -0.5), (1.25, -0.6), (1.05, -0.3)].map(|(x, y)| Point::new(x, y));
    assert_eq!(check_polygon(&dart), Err("polygon is not convex"));
    let mut reversed = dart;
    reversed.reverse();
    assert_eq!(check_polygon(&reversed), Err("polygon is not convex"));
}

#[test]
fn every_number_has_a_physical_range() {
    use ErrorKind::*;
    // (scenario, from, to, path, kind): the values issue 10 flew, hung or silently changed.
    let cases: &[(&str, &str, &str, &str, ErrorKind)] = &[
        (
            "sncf",
            "takeoff_duration_s = 2.5",
            "takeoff_duration_s = 1e7",
            "flight.takeoff_duration_s",
            OutOfRange,
        ),
        (
            "sncf",
            "takeoff_duration_s = 2.5",
            "takeoff_duration_s = 1e300",
            "flight.takeoff_duration_s",
            OutOfRange,
        ),
        (
            "sncf",
            "takeoff_duration_s = 2.5",
            "takeoff_duration_s = 1e-9",
            "flight.takeoff_duration_s",
            Combination,
        ),
        (
            "sncf",
            "landing_duration_s = 2.5",
            "landing_duration_s = 0.5",
            "flight.landing_duration_s",
            Combination,
        ),
        (
            "sncf",
            "altitude_m = 1.0",
            "altitude_m = 1e-9",
            "flight.altitude_m",
            OutOfRange,
        ),
        (
            "sncf",
            "min_separation_m = 0.15",
            "min_separation_m = 100",
            "safety.min_separation_m",
            Combination,
        ),
        (
            "sncf",
            "link_loss_s = 0.5",
            "link_loss_s = 1e-9",
            "safety.link_loss_s",
            OutOfRange,
        ),
        (
            "sncf",
            "link_loss_s = 0.5",
            "link_loss_s = 1.5",
            "safety.link_loss_s",
            OutOfRange,
        ),
        (
            "sncf",
            "tracking_error_limit_m = 0.15",
            "tracking_error_limit_m = 1e9",
            "safety.tracking_error_limit_m",
            OutOfRange,
        ),
        (
            "sncf",
            "mocap_stale_s = 0.1",
            "mocap_stale_s = 1e9",
            "safety.mocap_stale_s",
            OutOfRange,
        ),
        (
            "sncf",
            "speed_limit_mps = 0.8",
            "speed_limit_mps = 1e9",
            "safety.speed_limit_mps",
            OutOfRange,
        ),
        (
            "sncf",
            "link_loss_s = 0.5",
            "link_loss_s = 0.5\nack_rate_min = 1e-9",
            "safety.ack_rate_min",
            OutOfRange,
        ),
        (
            "sncf",
            "link_loss_s = 0.5",
            "link_loss_s = 0.5\nunicast_latency_max_s = 1e9",
            "safety.unicast_latency_max_s",
            OutOfRange,
        ),
        (
            "sncf",
            "link_loss_s = 0.5",
            "link_loss_s = 0.5\nmocap_rate_max_hz = 1e9",
            "safety.mocap_rate_max_hz",
            OutOfRange,
        ),
        (
            "sncf",
            "external_pose_rate_hz = 100.0",
            "external_pose_rate_hz = 1e-9",
            "radio.external_pose_rate_hz",
            OutOfRange,
        ),
        (
            "sncf",
            "command_repeats = 15",
            "command_repeats = 300",
            "radio.command_repeats",
            OutOfRange,
        ),
        (
            "sncf",
            "mocap_latency_s = 0.005",
            "mocap_latency_s = 1e300",
            "simulation.mocap_latency_s",
            OutOfRange,
        ),
        (
            "sncf",
            "mocap_rate_hz = 100.0",
            "mocap_rate_hz = 1e9",
            "simulation.mocap_rate_hz",
            OutOfRange,
        ),
        (
            "sncf",
            "packet_loss_ratio = 0.02",
            "packet_loss_ratio = 0.99",
            "simulation.packet_loss_ratio",
            OutOfRange,
        ),
        (
            "sncf",
            "x_m = [-2.5, 2.5]",
            "x_m = [-1e308, 1e308]",
            "arena.x_m",
            OutOfRange,
        ),
        (
            "tvc",
            "\ndt_s = 0.5",
            "\ndt_s = 1e-300",
            "tvc.dt_s",
            OutOfRange,
        ),
        (
            "tvc",
            "\nn_tau = 3",
            "\nn_tau = 100000",
            "tvc.n_tau",
            OutOfRange,
        ),
        ("tvc", "\nn_tau = 3", "\nn_tau = 1", "tvc.dt_s", Combination),
        (
            "tvnc",
            "kind = \"crazyradio_pa\"",
            "kind = \"crazyradio_pa\"\ncapacity_pps = 1e300",
            "radio.dongles[0].capacity_pps",
            OutOfRange,
        ),
        (
            "sole",
            "nodes_along = 101",
            "nodes_along = 100000",
            "sole.nodes_along",
            OutOfRange,
        ),
    ];
    let fleet = fleet_text();
    for (scenario, from, to, path, kind) in cases {
        let text = shipped_text(scenario);
        assert!(text.contains(from), "{scenario}: `{from}` not found");
        let errs = parse_with_fleet(&text.replacen(from, to, 1), &fleet)
            .err()
            .unwrap_or_else(|| panic!("{scenario} with `{to}` validated"));
        let first = &errs.errors()[0];
        assert_eq!(
            (first.path.to_string().as_str(), first.kind),
            (*path, *kind),
            "{scenario}: `{to}`\n{errs}"
        );
        // Every refusal says what is allowed, with numbers.
        assert!(first.allowed.chars().any(|c| c.is_ascii_digit()), "{first}");
        // One wrong value, one error: a refused value does not stand in for a derived check
        // (a refused capacity_pps was taken as 1 transfer/s and failed the budget too).
        assert_eq!(errs.errors().len(), 1, "{scenario}: `{to}`\n{errs}");
    }
}

#[test]
fn params_may_replace_the_stations_own_settings_only_with_override() {
    for (entry, name) in [
        ("\"stabilizer.estimator\" = 1", "stabilizer.estimator"),
        ("commander.enHighLevel = 0", "commander.enHighLevel"),
        (
            "[params.stabilizer]\ncontroller = 1",
            "stabilizer.controller",
        ),
    ] {
        let table = format!("\n[params]\n{entry}\n");
        let text = shipped_text("sncf") + &table;
        let errs = parse_with_fleet(&text, &fleet_text()).unwrap_err();
        let e = &errs.errors()[0];
        assert_eq!(e.kind, ErrorKind::Combination, "{errs}");
        assert!(
            e.path
                .to_string()
                .ends_with(name.split('.').nth(1).unwrap()),
            "{e}"
        );
        assert!(
            e.message
                .contains(&format!("replaces the station's own setting {name}")),
            "{e}"
        );
        assert!(e.allowed.contains("override = true"), "{e}");
        // Said explicitly, it is taken, and the scenario records that it overrides.
        let text =
            shipped_text("sncf") + &table.replacen("[params]\n", "[params]\noverride = true\n", 1);
        let s = parse_with_fleet(&text, &fleet_text()).unwrap_or_else(|e| panic!("{e}"));
        assert!(s.params_override());
        assert!(
            s.params().iter().any(|(n, _)| n == name),
            "{:?}",
            s.params()
        );
    }
    // Other parameters need no override; a boolean is not a parameter value.
    let s = parse_with_fleet(
        &(shipped_text("sncf") + "\n[params]\n\"posCtlPid.xyVelMax\" = 0.5\n"),
        &fleet_text(),
    )
    .unwrap();
    assert!(!s.params_override());
    let errs = parse_with_fleet(
        &(shipped_text("sncf") + "\n[params]\n\"ring.effect\" = true\noverride = 1\n"),
        &fleet_text(),
    )
    .unwrap_err();
    let kinds: Vec<(String, ErrorKind)> = errs
        .errors()
        .iter()
        .map(|e| (e.path.to_string(), e.kind))
        .collect();
    assert_eq!(
        kinds,
        [
            ("params.override".to_owned(), ErrorKind::WrongType),
            ("params.ring.effect".to_owned(), ErrorKind::WrongType)
        ],
        "{errs}"
    );
    // Each entry is written to every Crazyflie before take-off: a bounded list.
    let many: String = (0..65).map(|k| format!("p{k} = 1\n")).collect();
    let errs = parse_with_fleet(
        &(shipped_text("sncf") + "\n[params.g]\n" + &many),
        &fleet_text(),
    )
    .unwrap_err();
    assert_eq!(errs.errors()[0].path.to_string(), "params", "{errs}");
    assert!(errs.to_string().contains("at most 64"), "{errs}");
}
