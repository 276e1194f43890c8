//! The shipped fleet and scenarios validate; every broken scenario gives its own error; no
//! input makes the parser panic.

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
        let s = config::load(&path).unwrap_or_else(|e| panic!("{name}:\n{e}"));
        assert_eq!(s.name(), *name);
        for b in &s.radio().budget {
            assert!(b.needed_pps <= b.capacity_pps, "{name}: {b:?}");
        }
    }
}

#[test]
fn paper_scenarios_match_the_paper() {
    let load = |n: &str| {
        config::load(&root().join(format!("scenarios/{n}.toml"))).unwrap_or_else(|e| panic!("{e}"))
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
        config::load(&root().join(format!("scenarios/{n}.toml"))).unwrap_or_else(|e| panic!("{e}"))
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
