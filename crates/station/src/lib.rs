//! `streamline-station`: the ground station's library.
//!
//! * [`config`]: the fleet file (`config/fleet.toml`) and scenarios (`scenarios/*.toml`),
//!   parsed in two phases and validated into types that cannot hold an invalid state (reference:
//!   `docs/scenarios.md`).
//! * [`rehearse`]: a plan-only rehearsal on virtual time, for `streamline check`.
//! * [`separation`]: the separation layer between the reference filter and the setpoints,
//!   shared by the flight loop and the rehearsal.
//! * [`flight`]: the sans-IO control loop of a flight (phases, health, planner, safety
//!   monitor), stepped by a harness with `tick(now, uplink, poses)`.
//! * [`preflight`]: the check, before take-off, that every Crazyflie stands at its scenario
//!   start and no two bodies are one.
//! * [`setup`]: one Crazyflie made ready to fly (parameter TOC and writes, battery log block)
//!   and its battery thresholds.
//! * [`uplink`]: the port the loop sends CRTP packets through; the binary implements it over
//!   the radio crate.
//!
//! ```
//! use streamline_station::config::{self, FleetSource, Mode};
//!
//! let fleet = r#"
//! [types.cf21]
//! battery_warning_v = 3.8
//! battery_critical_v = 3.7
//!
//! [[crazyflies]]
//! id = "cf1"
//! uri = "radio://0/80/2M/E7E7E7E701"
//! initial_position_m = [-1.0, 0.0, 0.0]
//! type = "cf21"
//! "#;
//! let scenario = r#"
//! duration_s = 10.0
//! mode = "sncf"
//! fleet.file = "fleet.toml"
//! arena = { x_m = [-2.5, 2.5], y_m = [-2.5, 2.5], z_m = [0.0, 2.0] }
//! flight.altitude_m = 1.0
//! safety = { eta_m = 0.05, mu_m = 0.05, speed_limit_mps = 1.0, min_separation_m = 0.15 }
//! sncf = { speed_mps = 0.3, heading_deg = 0.0, exclusion_radius_m = 0.4 }
//!
//! [[teams]]
//! name = "all"
//! members = ["cf1"]
//! goals_m = [[1.5, 0.0]]
//! "#;
//! let mut resolve = |_: &str| Ok(FleetSource { name: "fleet.toml".into(), text: fleet.into() });
//! let s = config::parse_scenario(scenario, "s.toml", &mut resolve).unwrap();
//! assert!(matches!(s.mode(), Mode::Sncf(_)));
//!
//! let err = config::parse_scenario(&scenario.replace("speed_mps = 0.3", "speed_kmh = 1"), "s.toml", &mut resolve)
//!     .unwrap_err();
//! assert_eq!(
//!     err.to_string(),
//!     "s.toml:8:10: sncf.speed_kmh: wrong unit: this key is `speed_mps`, in the unit its \
//!      suffix names (given: `speed_kmh`; allowed: `speed_mps`)"
//! );
//! ```
//!
//! Features: none. Depends on `streamline-core`, `streamline-crtp` and `streamline-flow`, not
//! on the radio, mocap or simulator crates: URIs are checked for shape here and parsed by the
//! radio crate in the binary, and the loop cannot tell a simulated fleet from a real one.

#![deny(missing_docs)]

pub mod config;
pub mod flight;
pub mod judge;
pub mod preflight;
pub mod rehearse;
pub mod separation;
pub mod setup;
pub mod uplink;
