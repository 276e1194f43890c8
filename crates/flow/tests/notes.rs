//! Notes §2.1-§2.2 reproduced: 251 traced streamlines per case, `Delta = 0.4 m`.

#![allow(clippy::unwrap_used)] // test helpers outside #[test] fns; a panic is a test failure

use streamline_flow::team::nudged_psi;
use streamline_flow::verify::{TraceOptions, TraceReport, linspace, trace_streamlines};
use streamline_flow::{C64, Disc, ExclusionModel, Field, FieldOptions};

const DELTA: f64 = 0.4;

fn discs(centres: &[(f64, f64)]) -> Vec<Disc> {
    centres
        .iter()
        .map(|&(x, y)| Disc {
            centre: C64::new(x, y),
            radius: DELTA,
        })
        .collect()
}

fn field(model: ExclusionModel, d: &[Disc]) -> Field {
    // The literal forms' streamlines do enter the discs; let the inverse map follow them there
    // (check radius zero) so the measurement shows where they really go.
    let check_tolerance_m = if model == ExclusionModel::CircleTheorem {
        1e-3
    } else {
        DELTA
    };
    let opts = FieldOptions {
        model,
        check_tolerance_m,
        ..FieldOptions::default()
    };
    Field::build(0.0, d, &opts).unwrap()
}

/// 251 streamlines spanning the bodies with a 1.5 m margin each side, in `psi` units.
fn psis(f: &Field, d: &[Disc]) -> Vec<f64> {
    let lo = d.iter().map(|d| d.centre.im).fold(f64::INFINITY, f64::min) - 1.5;
    let hi = d
        .iter()
        .map(|d| d.centre.im)
        .fold(f64::NEG_INFINITY, f64::max)
        + 1.5;
    // Off the dividing streamlines by 5 mm, as the planner's nudge would put an agent.
    let start = C64::new(-10.0, 0.0);
    linspace(lo * f.uniform_speed(), hi * f.uniform_speed(), 251)
        .into_iter()
        .map(|p| nudged_psi(f, start, p, 0.005))
        .collect()
}

fn trace(model: ExclusionModel, centres: &[(f64, f64)]) -> (Vec<Disc>, TraceReport) {
    let d = discs(centres);
    let f = field(model, &d);
    let opts = TraceOptions {
        step_m: 0.01,
        ..TraceOptions::default()
    };
    let r = trace_streamlines(&f, &d, &psis(&f, &d), &opts);
    assert_eq!(r.streamlines, 251);
    (d, r)
}

const SINGLE: &[(f64, f64)] = &[(0.0, 0.0)];
const FAR_PAIR: &[(f64, f64)] = &[(0.0, 0.0), (0.0, 2.0)];
const CLOSE_PAIR: &[(f64, f64)] = &[(0.0, 0.0), (0.0, 0.9)];
const STAGGERED: &[(f64, f64)] = &[(0.0, 0.0), (1.0, 0.5)];

#[test]
fn summed_uniform_term_shrinks_the_zone_to_delta_over_sqrt_h() {
    // Notes §2.1: two singular agents 2 m apart; the paper's literal Eq. MainTransformation
    // lets streamlines in to about 0.283 m = 0.4 / sqrt(2).
    let (d, paper) = trace(ExclusionModel::PaperSummed, FAR_PAIR);
    let worst = paper.closest.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(
        (worst - DELTA / 2f64.sqrt()).abs() < 0.01,
        "paper form: closest {worst}"
    );
    // One uniform term of unit speed: 0.396 m in the notes (plain doublets, no images).
    let (_, normalised) = trace(ExclusionModel::Superposition, FAR_PAIR);
    let worst_n = normalised
        .closest
        .iter()
        .cloned()
        .fold(f64::INFINITY, f64::min);
    assert!((worst_n - 0.396).abs() < 0.01, "normalised: {worst_n}");
    assert!(worst_n < DELTA, "still slightly inside without images");
    assert_eq!(paper.newton_failures + normalised.newton_failures, 0);
    let _ = d;
}

#[test]
fn plain_superposition_lets_streamlines_into_close_and_staggered_zones() {
    // Notes §2.2: close pair 0.344 m; staggered pair: streamlines run into the second zone.
    let (d, close) = trace(ExclusionModel::Superposition, CLOSE_PAIR);
    let w = close.worst_clearance(&d) + DELTA;
    assert!((w - 0.344).abs() < 0.01, "close pair: {w}");
    let (d, stag) = trace(ExclusionModel::Superposition, STAGGERED);
    assert!(
        stag.worst_clearance(&d) < -0.3,
        "staggered: a streamline passes {} m from a singular agent",
        stag.worst_clearance(&d) + DELTA
    );
    // And an inverse map that refuses to enter the discs (as the planner's does) fails there.
    let opts = FieldOptions {
        model: ExclusionModel::Superposition,
        ..FieldOptions::default()
    };
    let f = Field::build(0.0, &d, &opts).unwrap();
    let r = trace_streamlines(
        &f,
        &d,
        &psis(&f, &d),
        &TraceOptions {
            step_m: 0.01,
            ..TraceOptions::default()
        },
    );
    assert!(r.newton_failures > 100, "{} failures", r.newton_failures);
}

#[test]
fn corrected_field_keeps_every_streamline_outside_every_zone() {
    for (name, centres) in [
        ("single", SINGLE),
        ("far pair", FAR_PAIR),
        ("close pair", CLOSE_PAIR),
        ("staggered pair", STAGGERED),
    ] {
        let (d, r) = trace(ExclusionModel::CircleTheorem, centres);
        assert_eq!(r.newton_failures, 0, "{name}: Newton failures");
        assert_eq!(r.abandoned, 0, "{name}");
        assert!(r.points > 251 * 1000, "{name}: {} points", r.points);
        let worst = r.worst_clearance(&d);
        assert!(
            worst >= -1e-3,
            "{name}: a streamline enters a zone by {} m",
            -worst
        );
        // And the lines nearest the bodies do hug them (the test is not vacuous).
        assert!(worst < 0.01, "{name}: closest line {worst} m outside");
    }
}
