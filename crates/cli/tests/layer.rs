//! The separation layer end to end (issue 11 section 1): the shipped TVNC scenario with its
//! first intruder (cf4) sent 6 s early, so that it crosses through the cooperative team
//! instead of behind it. `check` refuses that scenario; flown anyway (`--fast --force`), the
//! flow planner alone brings two teammates within 0.15 m, and with the layer no two come
//! closer than `2 (eta + mu)` less the tracking error, no healthy agent goes deeper than `eta`
//! into an exclusion zone, and the records say what the layer did.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde_json::Value;

mod common;
use common::{edited_scenario, events, run_with_limit, scratch_in, summary, text};

/// `2 (eta + mu)` of the scenario, metres.
const BOUND: f64 = 0.24;
/// `eta` of the scenario, metres.
const ETA: f64 = 0.05;

fn crossing(dir: &Path, layer: bool) -> PathBuf {
    edited_scenario(
        "tvnc",
        dir,
        &format!("crossing-{layer}.toml"),
        &[
            ("start_s = 8.0", "start_s = 2.0"),
            (
                "min_separation_m = 0.15",
                &format!("min_separation_m = 0.15\nseparation_layer = {layer}"),
            ),
        ],
    )
}

fn fly(dir: &Path, layer: bool) -> (Value, Vec<Value>, String) {
    let scenario = crossing(dir, layer);
    let run = dir.join(format!("run-{layer}"));
    let o = run_with_limit(
        &[
            "fly",
            scenario.to_str().unwrap(),
            "--fast",
            "--force",
            "--out",
            run.to_str().unwrap(),
        ],
        Duration::from_secs(120),
    );
    let stdout = text(&o.stdout);
    assert!(o.status.success(), "{stdout}\n{}", text(&o.stderr));
    (summary(&run), events(&run), stdout)
}

fn closest(s: &Value, which: &str) -> f64 {
    s["min_separation_m"][which]["distance_m"].as_f64().unwrap()
}

#[test]
fn an_intruder_through_the_team_keeps_no_pair_below_the_bound_with_the_layer() {
    let dir = scratch_in("layer", "crossing");
    let (off, off_events, _) = fly(&dir, false);
    assert!(off["safety_layer"].is_null(), "{}", off["safety_layer"]);
    assert!(
        off_events.iter().all(|e| e["kind"] != "layer_on"),
        "no layer, no layer events"
    );
    // The planner alone: a near collision.
    assert!(
        closest(&off, "cooperative") < 0.2,
        "{}",
        off["min_separation_m"]
    );

    let (on, on_events, stdout) = fly(&dir, true);
    let layer = &on["safety_layer"];
    assert!(layer["ticks_active"].as_u64().unwrap() > 100, "{layer}");
    assert!(
        layer["largest_change_mps"].as_f64().unwrap() > 0.0,
        "{layer}"
    );
    assert_eq!(
        layer["agents_affected"].as_array().unwrap().len(),
        3,
        "{layer}"
    );
    // Measured positions are within the tracking error of their references, which the layer
    // keeps 2 (eta + mu) apart and outside the zones.
    let pair = closest(&on, "cooperative");
    assert!(pair >= BOUND - 0.02, "closest teammates {pair} m");
    let zone = closest(&on, "to_singular");
    assert!(zone >= -ETA, "{zone} m into an exclusion zone");
    // Every agent the layer took on appears in a layer_on event, and was let go again by the
    // end (landing takes every agent out of its care).
    let on_count = on_events.iter().filter(|e| e["kind"] == "layer_on").count();
    let off_count = on_events
        .iter()
        .filter(|e| e["kind"] == "layer_off")
        .count();
    assert!(on_count >= 3, "{on_count} layer_on events");
    assert_eq!(on_count, off_count);
    assert!(
        stdout.contains("separation layer      changed velocities on"),
        "{stdout}"
    );
}

/// Run 250 of the seed-1 SNCF campaign (`docs/safety.md`): its third failure (cf5, a hover
/// failure detected as a lost link) comes beside two teammates the flow had squeezed towards
/// it. Without re-spacing they are already deep in cf5's new zone when it opens; with it
/// (the default) no healthy agent is ever more than `eta` inside any zone.
#[test]
fn re_spacing_keeps_a_failure_beside_teammates_within_eta_of_its_zone() {
    let dir = scratch_in("layer", "respace");
    let out = dir.join("sweep");
    let o = common::streamline(&[
        "sweep",
        "--generate",
        "sncf",
        "--runs",
        "251",
        "--shard",
        "251/251",
        "--seed",
        "1",
        "--planner",
        "flow",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let scenario = out.join("scenarios/sncf-g0250.toml");
    let fly = |file: &Path, run: &str| {
        let run = dir.join(run);
        let o = run_with_limit(
            &[
                "fly",
                file.to_str().unwrap(),
                "--fast",
                "--force",
                "--out",
                run.to_str().unwrap(),
            ],
            Duration::from_secs(300),
        );
        assert!(o.status.success(), "{}", text(&o.stderr));
        let s = summary(&run);
        (closest(&s, "to_singular"), closest(&s, "cooperative"))
    };
    let (zone_on, pair_on) = fly(&scenario, "on");
    assert!(zone_on >= -ETA, "{zone_on} m into a zone with re-spacing");
    assert!(pair_on >= 0.45 - 2.0 * ETA, "teammates {pair_on} m apart");
    let text_on = std::fs::read_to_string(&scenario).unwrap();
    let off = dir.join("off.toml");
    std::fs::write(
        &off,
        text_on.replace("[safety]\n", "[safety]\nlayer_respace = false\n"),
    )
    .unwrap();
    let (zone_off, _) = fly(&off, "off");
    assert!(
        zone_off < -ETA,
        "without re-spacing the zone opens on a teammate ({zone_off} m): the scene no longer tests anything"
    );
}
