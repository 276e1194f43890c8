//! The figures of a sweep, from its rows alone (so that a merged campaign draws the same
//! bytes): the distribution of the closest approach against `2 mu` and `2(eta + mu)`, the
//! share of healthy goals reached, and flow against ORCA per run. SVG through plotters, as
//! `streamline plot` draws.

use anyhow::Context;
use plotters::prelude::*;

/// One flight of the sweep, as the figures see it.
pub struct Point {
    /// Run index.
    pub run: usize,
    /// `flow` or `orca`.
    pub planner: String,
    /// Closest healthy pair over the mission, metres.
    pub closest_m: Option<f64>,
    /// Healthy goals (reached, of).
    pub goals: Option<(f64, f64)>,
    /// `2 mu`, metres.
    pub contact_m: Option<f64>,
    /// `2 (eta + mu)`, metres.
    pub bound_m: Option<f64>,
}

const FLOW: RGBColor = RGBColor(0, 114, 178);
const ORCA: RGBColor = RGBColor(230, 159, 0);
const CONTACT: RGBColor = RGBColor(192, 0, 0);
const BOUND: RGBColor = RGBColor(90, 90, 90);
const W: u32 = 1200;
const H: u32 = 800;

fn colour(p: &str) -> RGBColor {
    if p == "orca" { ORCA } else { FLOW }
}

fn planners(points: &[Point]) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for p in points {
        if !v.contains(&p.planner) {
            v.push(p.planner.clone());
        }
    }
    v
}

fn first(points: &[Point], f: impl Fn(&Point) -> Option<f64>) -> Option<f64> {
    points.iter().find_map(f)
}

/// Histogram bins of width `BIN_M` over [0, top).
const BIN_M: f64 = 0.02;

/// Every figure: (file name, SVG text).
pub fn all(points: &[Point]) -> anyhow::Result<Vec<(&'static str, String)>> {
    let mut out = vec![
        ("closest.svg", closest(points)?),
        ("goals.svg", goals(points)?),
    ];
    let ps = planners(points);
    if ps.len() == 2 {
        out.push(("flow_vs_orca.svg", versus(points)?));
    }
    Ok(out)
}

fn closest(points: &[Point]) -> anyhow::Result<String> {
    let ps = planners(points);
    let top = points
        .iter()
        .filter_map(|p| p.closest_m)
        .fold(0.5_f64, f64::max)
        .min(5.0);
    let bins = (top / BIN_M).ceil() as usize + 1;
    let mut counts = vec![vec![0usize; bins]; ps.len()];
    for p in points {
        if let (Some(d), Some(k)) = (p.closest_m, ps.iter().position(|q| *q == p.planner)) {
            let b = ((d.max(0.0) / BIN_M) as usize).min(bins - 1);
            counts[k][b] += 1;
        }
    }
    let ymax = counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64 * 1.1;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (W, H)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("closest healthy pair per run", ("sans-serif", 36))
            .margin(20)
            .x_label_area_size(70)
            .y_label_area_size(90)
            .build_cartesian_2d(0.0..(bins as f64 * BIN_M), 0.0..ymax)?;
        chart
            .configure_mesh()
            .x_desc("closest healthy pair over the mission (m)")
            .y_desc("runs")
            .label_style(("sans-serif", 24))
            .draw()?;
        let width = BIN_M / ps.len().max(1) as f64;
        for (k, p) in ps.iter().enumerate() {
            let c = colour(p);
            chart
                .draw_series(counts[k].iter().enumerate().filter(|(_, n)| **n > 0).map(
                    |(b, n)| {
                        let x0 = b as f64 * BIN_M + k as f64 * width;
                        Rectangle::new([(x0, 0.0), (x0 + width, *n as f64)], c.filled())
                    },
                ))?
                .label(p.as_str())
                .legend(move |(x, y)| Rectangle::new([(x, y - 8), (x + 20, y + 8)], c.filled()));
        }
        for (label, v, c) in [
            ("2 mu", first(points, |p| p.contact_m), CONTACT),
            ("2 (eta + mu)", first(points, |p| p.bound_m), BOUND),
        ] {
            if let Some(v) = v {
                chart
                    .draw_series(LineSeries::new([(v, 0.0), (v, ymax)], c.stroke_width(3)))?
                    .label(format!("{label} = {v:.2} m"))
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 20, y)], c.stroke_width(3))
                    });
            }
        }
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 24))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        root.present().context("cannot draw closest.svg")?;
    }
    Ok(svg)
}

fn goals(points: &[Point]) -> anyhow::Result<String> {
    let ps = planners(points);
    // Share of healthy goals reached, in tenths (1.0 its own bin).
    let mut counts = vec![vec![0usize; 11]; ps.len()];
    for p in points {
        if let (Some((r, t)), Some(k)) = (p.goals, ps.iter().position(|q| *q == p.planner)) {
            let share = if t > 0.0 { r / t } else { 1.0 };
            counts[k][((share * 10.0).floor() as usize).min(10)] += 1;
        }
    }
    let ymax = counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64 * 1.1;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (W, H)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("healthy goals reached per run", ("sans-serif", 36))
            .margin(20)
            .x_label_area_size(70)
            .y_label_area_size(90)
            .build_cartesian_2d(0.0..1.1, 0.0..ymax)?;
        chart
            .configure_mesh()
            .x_desc("share of the healthy agents at their goal (1.0: all)")
            .y_desc("runs")
            .label_style(("sans-serif", 24))
            .draw()?;
        let width = 0.1 / ps.len().max(1) as f64;
        for (k, p) in ps.iter().enumerate() {
            let c = colour(p);
            chart
                .draw_series(counts[k].iter().enumerate().filter(|(_, n)| **n > 0).map(
                    |(b, n)| {
                        let x0 = b as f64 * 0.1 + k as f64 * width;
                        Rectangle::new([(x0, 0.0), (x0 + width, *n as f64)], c.filled())
                    },
                ))?
                .label(p.as_str())
                .legend(move |(x, y)| Rectangle::new([(x, y - 8), (x + 20, y + 8)], c.filled()));
        }
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 24))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        root.present().context("cannot draw goals.svg")?;
    }
    Ok(svg)
}

fn versus(points: &[Point]) -> anyhow::Result<String> {
    let get = |planner: &str, run: usize| {
        points
            .iter()
            .find(|p| p.planner == planner && p.run == run)
            .and_then(|p| p.closest_m)
    };
    let pairs: Vec<(f64, f64)> = points
        .iter()
        .filter(|p| p.planner == "flow")
        .filter_map(|p| Some((p.closest_m?, get("orca", p.run)?)))
        .collect();
    let top = pairs
        .iter()
        .flat_map(|(a, b)| [*a, *b])
        .fold(0.5_f64, f64::max)
        .min(5.0)
        * 1.05;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (H, H)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("closest healthy pair, same draws", ("sans-serif", 32))
            .margin(20)
            .x_label_area_size(70)
            .y_label_area_size(90)
            .build_cartesian_2d(0.0..top, 0.0..top)?;
        chart
            .configure_mesh()
            .x_desc("flow (m)")
            .y_desc("ORCA (m)")
            .label_style(("sans-serif", 24))
            .draw()?;
        chart.draw_series(LineSeries::new(
            [(0.0, 0.0), (top, top)],
            BOUND.stroke_width(1),
        ))?;
        for (v, c) in [
            (first(points, |p| p.contact_m), CONTACT),
            (first(points, |p| p.bound_m), BOUND),
        ] {
            if let Some(v) = v {
                chart.draw_series(LineSeries::new([(v, 0.0), (v, top)], c.stroke_width(2)))?;
                chart.draw_series(LineSeries::new([(0.0, v), (top, v)], c.stroke_width(2)))?;
            }
        }
        chart.draw_series(
            pairs
                .iter()
                .map(|&(a, b)| Circle::new((a, b), 6, FLOW.filled())),
        )?;
        root.present().context("cannot draw flow_vs_orca.svg")?;
    }
    Ok(svg)
}
