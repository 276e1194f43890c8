//! The figures of a run, drawn with plotters into SVG strings.
//!
//! Sized for a paper column: nominally 600 px wide with 18 px text, so that scaled to 3.5 in
//! the text reads at 8 pt (drawn at [`SCALE`] times that). Legends sit below the plot, never over the data. Nothing here reads the
//! clock or iterates a hash map, so the same run folder gives byte-identical files.

use anyhow::Context;
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use streamline_flow::sole::SoleMap;
use streamline_station::config::{Mode, Obstacle, Role, Scenario};
use streamline_station::rehearse::exclusion_radius;

use super::records::{Failure, Flight, Summary};

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;
type Chart<'a, 'b> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Team colours (Okabe-Ito, colour-blind safe), in team order.
const TEAM_COLOURS: [RGBColor; 6] = [
    RGBColor(0, 114, 178),
    RGBColor(230, 159, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(86, 180, 233),
    RGBColor(140, 86, 40),
];
/// Exclusion circles and failure markers; no team uses it.
pub const EXCLUSION_COLOUR: RGBColor = RGBColor(192, 0, 0);
const OBSTACLE_FILL: RGBColor = RGBColor(170, 170, 170);
const OBSTACLE_EDGE: RGBColor = RGBColor(90, 90, 90);
const GRID_GREY: RGBColor = RGBColor(225, 225, 225);

/// Every length below is drawn this many times larger than the nominal 600 px figure: plotters
/// rounds coordinates to whole pixels, and finer pixels keep the paths smooth when zoomed.
const SCALE: u32 = 2;

/// `n` nominal pixels.
const fn px(n: u32) -> u32 {
    n * SCALE
}

/// `n` nominal pixels, as a signed offset.
const fn off(n: i32) -> i32 {
    n * SCALE as i32
}

/// plotters divides font sizes by 1.24 in SVG: these give 17.7 and 19.4 nominal pixels.
const LABEL_FONT: f64 = 22.0 * SCALE as f64;
const DESC_FONT: f64 = 24.0 * SCALE as f64;
/// Plot area of the x-y figures along their longer side, pixels.
const MAP_PX: f64 = 480.0 * SCALE as f64;
const LEFT_PX: u32 = px(78);
const BOTTOM_PX: u32 = px(62);
const TOP_PX: u32 = px(22);
const RIGHT_PX: u32 = px(26);
const LEGEND_ROW_PX: u32 = px(28);

fn team_colour(k: usize) -> RGBColor {
    TEAM_COLOURS[k % TEAM_COLOURS.len()]
}

/// The shade desired paths are drawn in over the measured ones.
fn darker(c: RGBColor) -> RGBColor {
    let f = |v: u8| (f64::from(v) * 0.55).round() as u8;
    RGBColor(f(c.0), f(c.1), f(c.2))
}

fn font(size: f64) -> TextStyle<'static> {
    ("sans-serif", size).into_font().color(&BLACK)
}

/// What a legend entry shows beside its text.
#[derive(Clone, Copy)]
enum Swatch {
    /// A line; `dashed` with the paths' dash pattern.
    Line {
        colour: RGBColor,
        width: u32,
        dashed: bool,
    },
    /// A filled dot.
    Dot(RGBColor),
    /// A diagonal cross.
    Cross(RGBColor),
    /// A filled box.
    Area { fill: RGBColor, edge: RGBColor },
    /// An outlined ring, drawn as a polyline so that only the figure's real circles are
    /// `<circle>` elements.
    Ring(RGBColor),
}

struct Entry {
    label: String,
    swatch: Swatch,
}

fn entry(label: impl Into<String>, swatch: Swatch) -> Entry {
    Entry {
        label: label.into(),
        swatch,
    }
}

/// Spacing of the samples drawn along a path, metres.
const PATH_STEP_M: f64 = 0.015;

/// Legend text starts this far right of its entry's left edge, pixels.
const SWATCH_PX: i32 = off(46);

/// Two columns when every label fits in half the width (text estimated at 0.6 em a
/// character), else one.
fn legend_columns(entries: &[Entry], width: u32) -> usize {
    let half = (width.saturating_sub(LEFT_PX / 2) / 2) as f64 - f64::from(SWATCH_PX);
    let em = LABEL_FONT / 1.24;
    let fits = entries
        .iter()
        .all(|e| e.label.chars().count() as f64 * 0.6 * em <= half);
    if fits { 2 } else { 1 }
}

fn legend_height(entries: &[Entry], width: u32) -> u32 {
    let rows = entries.len().div_ceil(legend_columns(entries, width)) as u32;
    rows * LEGEND_ROW_PX + px(12)
}

/// Entries in rows, left to right, under the plot.
fn draw_legend(area: &Area<'_>, entries: &[Entry]) -> anyhow::Result<()> {
    let (w, _) = area.dim_in_pixel();
    let columns = legend_columns(entries, w);
    let col_w = (w.saturating_sub(LEFT_PX / 2)) as i32 / columns as i32;
    let text = font(LABEL_FONT).pos(Pos::new(HPos::Left, VPos::Center));
    for (n, e) in entries.iter().enumerate() {
        let x = (LEFT_PX / 2) as i32 + (n % columns) as i32 * col_w;
        let y = off(6) + (n / columns) as i32 * LEGEND_ROW_PX as i32 + LEGEND_ROW_PX as i32 / 2;
        let (a, b) = ((x, y), (x + off(36), y));
        match e.swatch {
            Swatch::Line {
                colour,
                width,
                dashed: false,
            } => area.draw(&PathElement::new(
                vec![a, b],
                colour.stroke_width(px(width)),
            ))?,
            Swatch::Line {
                colour,
                width,
                dashed: true,
            } => area.draw(&DashedPathElement::new(
                vec![a, b],
                px(10),
                px(6),
                colour.stroke_width(px(width)),
            ))?,
            Swatch::Dot(c) => area.draw(&Circle::new((x + off(18), y), px(5), c.filled()))?,
            Swatch::Cross(c) => {
                area.draw(&Cross::new((x + off(18), y), px(6), c.stroke_width(px(2))))?
            }
            Swatch::Area { fill, edge } => {
                area.draw(&Rectangle::new(
                    [(x + off(6), y - off(8)), (x + off(30), y + off(8))],
                    fill.filled(),
                ))?;
                area.draw(&Rectangle::new(
                    [(x + off(6), y - off(8)), (x + off(30), y + off(8))],
                    edge.stroke_width(px(1)),
                ))?;
            }
            Swatch::Ring(c) => {
                let ring: Vec<(i32, i32)> = (0..=24)
                    .map(|k| {
                        let a = k as f64 / 24.0 * std::f64::consts::TAU;
                        (
                            x + off(18) + (f64::from(px(9)) * a.cos()).round() as i32,
                            y + (f64::from(px(9)) * a.sin()).round() as i32,
                        )
                    })
                    .collect();
                area.draw(&PathElement::new(ring, c.stroke_width(px(2))))?;
            }
        }
        area.draw(&Text::new(
            e.label.clone(),
            (x + SWATCH_PX, y),
            text.clone(),
        ))?;
    }
    Ok(())
}

/// Keep a point only once it is `step` (data units) from the last one kept, and the last:
/// a path sampled every 10 ms repeats each pixel many times.
fn thin(points: impl IntoIterator<Item = (f64, f64)>, step: f64) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::new();
    let mut last = None;
    for p in points {
        match out.last() {
            Some(q) if (p.0 - q.0).hypot(p.1 - q.1) < step => last = Some(p),
            _ => {
                out.push(p);
                last = None;
            }
        }
    }
    if let Some(p) = last {
        out.push(p);
    }
    out
}

/// The x-y frame of a scenario's arena: plot size with equal scales, and pixels per metre.
struct MapFrame {
    x: (f64, f64),
    y: (f64, f64),
    plot_w: u32,
    plot_h: u32,
    px_per_m: f64,
}

impl MapFrame {
    fn of(s: &Scenario) -> Self {
        let a = s.arena();
        let (x, y) = ((a.min_m[0], a.max_m[0]), (a.min_m[1], a.max_m[1]));
        let px_per_m = MAP_PX / (x.1 - x.0).max(y.1 - y.0);
        MapFrame {
            x,
            y,
            plot_w: ((x.1 - x.0) * px_per_m).round() as u32,
            plot_h: ((y.1 - y.0) * px_per_m).round() as u32,
            px_per_m,
        }
    }

    fn chart_size(&self) -> (u32, u32) {
        (
            LEFT_PX + self.plot_w + RIGHT_PX,
            TOP_PX + self.plot_h + BOTTOM_PX,
        )
    }

    /// The chart, its axes labelled in metres; plot area exactly `plot_w` x `plot_h`, so that a
    /// metre is as long along x as along y.
    fn chart<'a, 'b>(&self, area: &'a Area<'b>) -> anyhow::Result<Chart<'a, 'b>> {
        let mut chart = ChartBuilder::on(area)
            .margin_top(TOP_PX)
            .margin_right(RIGHT_PX)
            .x_label_area_size(BOTTOM_PX)
            .y_label_area_size(LEFT_PX)
            .build_cartesian_2d(self.x.0..self.x.1, self.y.0..self.y.1)?;
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .bold_line_style(GRID_GREY.stroke_width(px(1)))
            .x_labels(11)
            .y_labels(11)
            .x_label_formatter(&|v| format!("{v:.1}"))
            .y_label_formatter(&|v| format!("{v:.1}"))
            .label_style(font(LABEL_FONT))
            .axis_desc_style(font(DESC_FONT))
            .x_desc("x (m)")
            .y_desc("y (m)")
            .draw()?;
        Ok(chart)
    }
}

/// Obstacles of the scenario (SOLE's rows), filled grey.
fn draw_obstacles(chart: &mut Chart<'_, '_>, s: &Scenario, frame: &MapFrame) -> anyhow::Result<()> {
    let Mode::Sole(m) = s.mode() else {
        return Ok(());
    };
    for o in m.rows.iter().flat_map(|r| r.obstacles.iter()) {
        match o {
            Obstacle::Circle { center, radius_m } => {
                let r = (radius_m * frame.px_per_m).round() as u32;
                chart.draw_series([
                    Circle::new((center.x, center.y), r, OBSTACLE_FILL.filled()),
                    Circle::new((center.x, center.y), r, OBSTACLE_EDGE.stroke_width(px(1))),
                ])?;
            }
            _ => {
                let outline: Vec<(f64, f64)> = o.outline().iter().map(|v| (v.x, v.y)).collect();
                let mut closed = outline.clone();
                if let Some(first) = outline.first() {
                    closed.push(*first);
                }
                chart.draw_series([Polygon::new(outline, OBSTACLE_FILL.filled())])?;
                chart.draw_series([PathElement::new(closed, OBSTACLE_EDGE.stroke_width(px(1)))])?;
            }
        }
    }
    Ok(())
}

fn draw_geofence(chart: &mut Chart<'_, '_>, s: &Scenario) -> anyhow::Result<()> {
    let g = s.geofence();
    let (x0, x1, y0, y1) = (g.min_m[0], g.max_m[0], g.min_m[1], g.max_m[1]);
    chart.draw_series([DashedPathElement::new(
        vec![(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)],
        px(4),
        px(4),
        BLACK.stroke_width(px(1)),
    )])?;
    Ok(())
}

fn is_sole(s: &Scenario) -> bool {
    matches!(s.mode(), Mode::Sole(_))
}

/// Start and goal markers of every scenario agent, and its id above the start.
fn draw_starts_and_goals(chart: &mut Chart<'_, '_>, s: &Scenario) -> anyhow::Result<()> {
    let label = font(LABEL_FONT).pos(Pos::new(HPos::Center, VPos::Bottom));
    for a in s.agents() {
        let c = team_colour(a.team);
        let (x, y) = (a.start.x, a.start.y);
        chart.draw_series([Circle::new((x, y), px(5), c.filled())])?;
        chart.draw_series([
            EmptyElement::at((x, y)) + Text::new(a.id.clone(), (0, -off(8)), label.clone())
        ])?;
        if let Some(g) = a.goal {
            chart.draw_series([Cross::new((g.x, g.y), px(6), c.stroke_width(px(2)))])?;
        }
    }
    Ok(())
}

fn team_entries(s: &Scenario) -> Vec<Entry> {
    s.teams()
        .iter()
        .enumerate()
        .map(|(k, t)| {
            // Unless the team's name says it already.
            let role = match t.role {
                Role::Noncooperative if !t.name.to_lowercase().contains("coop") => {
                    " (non-cooperative)"
                }
                _ => "",
            };
            entry(
                format!("team {}{role}", t.name),
                Swatch::Line {
                    colour: team_colour(k),
                    width: 3,
                    dashed: false,
                },
            )
        })
        .collect()
}

/// `paths.svg`: desired paths dashed, measured solid, one colour per team; start (dot) and
/// goal (cross) markers; exclusion circles at each failure; obstacles; the geofence.
pub fn paths(s: &Scenario, flight: &Flight, failures: &[Failure]) -> anyhow::Result<String> {
    let frame = MapFrame::of(s);
    let radius = exclusion_radius(s.mode());
    let mut entries = team_entries(s);
    entries.push(entry(
        "desired",
        Swatch::Line {
            colour: BLACK,
            width: 1,
            dashed: true,
        },
    ));
    entries.push(entry(
        "measured",
        Swatch::Line {
            colour: RGBColor(150, 150, 150),
            width: 3,
            dashed: false,
        },
    ));
    entries.push(entry("start", Swatch::Dot(BLACK)));
    entries.push(entry("goal", Swatch::Cross(BLACK)));
    if !failures.is_empty() && radius > 0.0 {
        entries.push(entry(
            format!("exclusion, Δ = {radius:.2} m"),
            Swatch::Ring(EXCLUSION_COLOUR),
        ));
        entries.push(entry("failure position", Swatch::Cross(EXCLUSION_COLOUR)));
    }
    if is_sole(s) {
        entries.push(entry(
            "obstacle",
            Swatch::Area {
                fill: OBSTACLE_FILL,
                edge: OBSTACLE_EDGE,
            },
        ));
    }
    entries.push(entry(
        "geofence",
        Swatch::Line {
            colour: BLACK,
            width: 1,
            dashed: true,
        },
    ));

    let (w, h) = frame.chart_size();
    let lh = legend_height(&entries, w);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (w, h + lh)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, bottom) = root.split_vertically(h);
        let mut chart = frame.chart(&top)?;
        draw_geofence(&mut chart, s)?;
        draw_obstacles(&mut chart, s, &frame)?;
        if radius > 0.0 {
            let r = (radius * frame.px_per_m).round() as u32;
            for f in failures {
                let c = (f.position_m[0], f.position_m[1]);
                chart.draw_series([
                    Circle::new(c, r, EXCLUSION_COLOUR.mix(0.1).filled()),
                    Circle::new(c, r, EXCLUSION_COLOUR.stroke_width(px(2))),
                ])?;
            }
        }
        // Samples 1.5 cm apart along the path (0.25 mm at column width): closer ones only draw
        // the mocap noise (a few mm per 10 ms tick) as a zigzag.
        let step = PATH_STEP_M.max(0.5 / frame.px_per_m);
        let team_of = |name: &str| s.teams().iter().position(|t| t.name == name).unwrap_or(0);
        // Measured underneath, wide; desired on top, dashed, darker: where tracking is good
        // the two coincide and both stay visible.
        for tr in &flight.tracks {
            let c = team_colour(team_of(&tr.team));
            let measured = thin(
                tr.samples
                    .iter()
                    .filter_map(|p| p.measured)
                    .map(|p| (p[0], p[1])),
                step,
            );
            chart.draw_series(LineSeries::new(measured, c.mix(0.6).stroke_width(px(3))))?;
        }
        for tr in &flight.tracks {
            let c = darker(team_colour(team_of(&tr.team)));
            let desired = thin(
                tr.samples
                    .iter()
                    .filter_map(|p| p.desired)
                    .map(|p| (p[0], p[1])),
                step,
            );
            chart.draw_series(DashedLineSeries::new(
                desired,
                px(10),
                px(6),
                c.stroke_width(px(3) / 2),
            ))?;
        }
        for f in failures {
            chart.draw_series([Cross::new(
                (f.position_m[0], f.position_m[1]),
                px(6),
                EXCLUSION_COLOUR.stroke_width(px(2)),
            )])?;
        }
        draw_starts_and_goals(&mut chart, s)?;
        draw_legend(&bottom, &entries)?;
        root.present()?;
    }
    Ok(svg)
}

pub use streamline_station::judge::SeparationSample;

/// The measured separations of the mission ticks ([`streamline_station::judge::separations`]).
pub fn separations(
    s: &Scenario,
    flight: &Flight,
    failures: &[Failure],
    summary: &Summary,
) -> Vec<SeparationSample> {
    streamline_station::judge::separations(
        flight,
        failures,
        summary.mission(),
        exclusion_radius(s.mode()),
    )
}

/// Maximal runs of consecutive samples that have a value.
fn runs(
    samples: &[SeparationSample],
    pick: impl Fn(&SeparationSample) -> Option<f64>,
) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut open = false;
    for p in samples {
        match pick(p) {
            Some(v) => {
                if !open {
                    out.push(Vec::new());
                    open = true;
                }
                if let Some(r) = out.last_mut() {
                    r.push((p.mission_t_s, v));
                }
            }
            None => open = false,
        }
    }
    out
}

/// The smallest value of a series, with its sample.
fn minimum(
    samples: &[SeparationSample],
    pick: impl Fn(&SeparationSample) -> Option<(f64, usize, usize)>,
) -> Option<(f64, f64, usize, usize)> {
    let mut best: Option<(f64, f64, usize, usize)> = None;
    for p in samples {
        if let Some((d, a, b)) = pick(p) {
            if best.is_none_or(|m| d < m.0) {
                best = Some((d, p.mission_t_s, a, b));
            }
        }
    }
    best
}

const COOP_COLOUR: RGBColor = RGBColor(0, 114, 178);
const SINGULAR_COLOUR: RGBColor = RGBColor(230, 159, 0);
const CROSS_COLOUR: RGBColor = RGBColor(0, 158, 115);

/// `separation.svg`: closest cooperative separation and closest approach to an exclusion circle
/// over mission time, against `2 (eta + mu)` and the monitor's `min_separation_m`; the failures'
/// detection times as vertical lines; each series' minimum marked and written out.
pub fn separation(
    s: &Scenario,
    flight: &Flight,
    failures: &[Failure],
    summary: &Summary,
) -> anyhow::Result<String> {
    let samples = separations(s, flight, failures, summary);
    let bound = s.safety().separation_bound_m();
    let min_sep = s.safety().min_separation_m;
    let coop = runs(&samples, |p| p.cooperative.map(|c| c.0));
    let sing = runs(&samples, |p| p.to_singular.map(|c| c.0));
    let cross = runs(&samples, |p| p.cross_team.map(|c| c.0));
    let coop_min = minimum(&samples, |p| p.cooperative);
    let sing_min = minimum(&samples, |p| p.to_singular);
    let cross_min = minimum(&samples, |p| p.cross_team);
    let name = |k: usize| flight.tracks.get(k).map_or("?", |t| t.agent.as_str());

    let values = samples
        .iter()
        .flat_map(|p| {
            [
                p.cooperative.map(|c| c.0),
                p.to_singular.map(|c| c.0),
                p.cross_team.map(|c| c.0),
            ]
        })
        .flatten();
    let (lo, hi) = values.fold((0.0_f64, bound.max(min_sep)), |(l, h), v| {
        (l.min(v), h.max(v))
    });
    let pad = 0.05 * (hi - lo).max(0.1);
    let (y0, y1) = (lo - pad, hi + 2.0 * pad);
    let t1 = summary.mission_s.max(1.0);

    let mut entries = Vec::new();
    let solid = |colour| Swatch::Line {
        colour,
        width: 2,
        dashed: false,
    };
    entries.push(entry("closest pair in a team", solid(COOP_COLOUR)));
    if !sing.is_empty() {
        entries.push(entry("clearance to exclusion", solid(SINGULAR_COLOUR)));
    }
    if !cross.is_empty() {
        entries.push(entry("closest pair across teams", solid(CROSS_COLOUR)));
    }
    entries.push(entry(
        format!("2(η + μ) = {bound:.2} m"),
        Swatch::Line {
            colour: BLACK,
            width: 2,
            dashed: true,
        },
    ));
    entries.push(entry(
        format!("min. separation {min_sep:.2} m"),
        Swatch::Line {
            colour: EXCLUSION_COLOUR,
            width: 2,
            dashed: true,
        },
    ));
    if !sing.is_empty() {
        entries.push(entry(
            "exclusion circle edge",
            Swatch::Line {
                colour: OBSTACLE_EDGE,
                width: 1,
                dashed: false,
            },
        ));
    }
    if !failures.is_empty() {
        entries.push(entry(
            "failure detected",
            Swatch::Line {
                colour: OBSTACLE_FILL,
                width: 1,
                dashed: true,
            },
        ));
    }

    let (plot_w, plot_h) = (px(480), px(300));
    let (w, h) = (LEFT_PX + plot_w + RIGHT_PX, TOP_PX + plot_h + BOTTOM_PX);
    let lh = legend_height(&entries, w);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (w, h + lh)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, bottom) = root.split_vertically(h);
        let mut chart = ChartBuilder::on(&top)
            .margin_top(TOP_PX)
            .margin_right(RIGHT_PX)
            .x_label_area_size(BOTTOM_PX)
            .y_label_area_size(LEFT_PX)
            .build_cartesian_2d(0.0..t1, y0..y1)?;
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .bold_line_style(GRID_GREY.stroke_width(px(1)))
            .x_labels(9)
            .y_labels(7)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.1}"))
            .label_style(font(LABEL_FONT))
            .axis_desc_style(font(DESC_FONT))
            .x_desc("mission time (s)")
            .y_desc("separation (m)")
            .draw()?;
        let label = font(LABEL_FONT - 2.0).pos(Pos::new(HPos::Left, VPos::Top));
        if let Some(t0) = summary.mission_start_s {
            for f in failures {
                let t = f.t_s - t0;
                chart.draw_series([DashedPathElement::new(
                    vec![(t, y0), (t, y1)],
                    px(4),
                    px(4),
                    OBSTACLE_FILL.stroke_width(px(1)),
                )])?;
                chart.draw_series([EmptyElement::at((t, y1))
                    + Text::new(f.agent.clone(), (off(4), off(4)), label.clone())])?;
            }
        }
        if !sing.is_empty() {
            chart.draw_series([PathElement::new(
                vec![(0.0, 0.0), (t1, 0.0)],
                OBSTACLE_EDGE.stroke_width(px(1)),
            )])?;
        }
        chart.draw_series(DashedLineSeries::new(
            [(0.0, bound), (t1, bound)],
            px(8),
            px(5),
            BLACK.stroke_width(px(2)),
        ))?;
        chart.draw_series(DashedLineSeries::new(
            [(0.0, min_sep), (t1, min_sep)],
            px(8),
            px(5),
            EXCLUSION_COLOUR.stroke_width(px(2)),
        ))?;
        let step = 0.5 * (t1 / plot_w as f64).min((y1 - y0) / plot_h as f64);
        for r in &sing {
            chart.draw_series(LineSeries::new(
                thin(r.iter().copied(), step),
                SINGULAR_COLOUR.stroke_width(px(2)),
            ))?;
        }
        for r in &cross {
            chart.draw_series(LineSeries::new(
                thin(r.iter().copied(), step),
                CROSS_COLOUR.stroke_width(px(2)),
            ))?;
        }
        for r in &coop {
            chart.draw_series(LineSeries::new(
                thin(r.iter().copied(), step),
                COOP_COLOUR.stroke_width(px(2)),
            ))?;
        }
        for (m, c) in [
            (coop_min, COOP_COLOUR),
            (sing_min, SINGULAR_COLOUR),
            (cross_min, CROSS_COLOUR),
        ] {
            if let Some((d, t, a, b)) = m {
                // Written on the side of the minimum with more room.
                let (h, dx) = if t > t1 / 2.0 {
                    (HPos::Right, -off(6))
                } else {
                    (HPos::Left, off(6))
                };
                let style = font(LABEL_FONT - 2.0).pos(Pos::new(h, VPos::Top));
                chart.draw_series([EmptyElement::at((t, d))
                    + Circle::new((0, 0), px(4), c.filled())
                    + Text::new(
                        format!("min {d:.3} m ({} / {})", name(a), name(b)),
                        (dx, off(4)),
                        style,
                    )])?;
            }
        }
        draw_legend(&bottom, &entries)?;
        root.present()?;
    }
    Ok(svg)
}

/// `sole_mesh.svg`: every channel's grid, its lines of constant `psi` (the streamlines agents
/// slide along) and of constant `phi`, the channel boundaries, the obstacles, starts and goals.
pub fn sole_mesh(s: &Scenario, map: &SoleMap) -> anyhow::Result<String> {
    let frame = MapFrame::of(s);
    let streamline = RGBColor(0, 114, 178);
    let mut entries = vec![
        entry(
            "channel boundary",
            Swatch::Line {
                colour: BLACK,
                width: 2,
                dashed: false,
            },
        ),
        entry(
            "streamline (ψ const.)",
            Swatch::Line {
                colour: streamline,
                width: 1,
                dashed: false,
            },
        ),
        entry(
            "grid line (φ const.)",
            Swatch::Line {
                colour: OBSTACLE_FILL,
                width: 1,
                dashed: false,
            },
        ),
        entry(
            "obstacle",
            Swatch::Area {
                fill: OBSTACLE_FILL,
                edge: OBSTACLE_EDGE,
            },
        ),
    ];
    entries.push(entry("start", Swatch::Dot(BLACK)));
    entries.push(entry("goal", Swatch::Cross(BLACK)));
    let (w, h) = frame.chart_size();
    let lh = legend_height(&entries, w);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (w, h + lh)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, bottom) = root.split_vertically(h);
        let mut chart = frame.chart(&top)?;
        draw_obstacles(&mut chart, s, &frame)?;
        let label = font(LABEL_FONT).pos(Pos::new(HPos::Center, VPos::Center));
        for j in 0..map.channel_count() {
            let g = map
                .grid(j)
                .with_context(|| format!("SOLE channel {j} has no grid"))?;
            // The station meshes with theta = 0: the channel frame is the world frame.
            let node = |i: usize, k: usize| {
                let n = k * g.nodes_phi + i;
                (
                    g.x.get(n).copied().unwrap_or(f64::NAN),
                    g.y.get(n).copied().unwrap_or(f64::NAN),
                )
            };
            for i in 0..g.nodes_phi {
                let line: Vec<(f64, f64)> = (0..g.nodes_psi).map(|k| node(i, k)).collect();
                chart.draw_series([PathElement::new(line, GRID_GREY.stroke_width(px(1)))])?;
            }
            for k in 0..g.nodes_psi {
                let line: Vec<(f64, f64)> = (0..g.nodes_phi).map(|i| node(i, k)).collect();
                let boundary = k == 0 || k + 1 == g.nodes_psi;
                let style = if boundary {
                    BLACK.stroke_width(px(2))
                } else {
                    streamline.mix(0.6).stroke_width(px(1))
                };
                chart.draw_series([PathElement::new(line, style)])?;
            }
            let mid = node(g.nodes_phi / 2, g.nodes_psi / 2);
            chart.draw_series([Text::new(format!("N{j}"), mid, label.clone())])?;
        }
        draw_starts_and_goals(&mut chart, s)?;
        draw_legend(&bottom, &entries)?;
        root.present()?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn thinning_keeps_the_ends_and_drops_repeats() {
        let pts = [
            (0.0, 0.0),
            (0.001, 0.0),
            (0.002, 0.0),
            (1.0, 0.0),
            (1.0005, 0.0),
        ];
        assert_eq!(thin(pts, 0.01), vec![(0.0, 0.0), (1.0, 0.0), (1.0005, 0.0)]);
        assert_eq!(thin([(0.0, 0.0)], 0.01), vec![(0.0, 0.0)]);
        assert!(thin([], 0.01).is_empty());
    }

    #[test]
    fn legend_goes_to_one_column_when_a_label_is_too_long() {
        let dot = Swatch::Dot(BLACK);
        let short = [
            entry("start", dot),
            entry("goal", dot),
            entry("desired", dot),
        ];
        assert_eq!(legend_columns(&short, px(600)), 2);
        assert_eq!(legend_height(&short, px(600)), 2 * LEGEND_ROW_PX + px(12));
        let long = [entry("start", dot), entry("x".repeat(40), dot)];
        assert_eq!(legend_columns(&long, px(600)), 1);
        assert_eq!(legend_height(&long, px(600)), 2 * LEGEND_ROW_PX + px(12));
    }

    #[test]
    fn runs_break_where_a_series_has_no_value() {
        let s = |t: f64, v: Option<f64>| SeparationSample {
            mission_t_s: t,
            cooperative: v.map(|v| (v, 0, 1)),
            to_singular: None,
            cross_team: None,
        };
        let samples = [
            s(0.0, Some(1.0)),
            s(1.0, Some(2.0)),
            s(2.0, None),
            s(3.0, Some(0.5)),
        ];
        let r = runs(&samples, |p| p.cooperative.map(|c| c.0));
        assert_eq!(r, vec![vec![(0.0, 1.0), (1.0, 2.0)], vec![(3.0, 0.5)]]);
        assert_eq!(minimum(&samples, |p| p.cooperative), Some((0.5, 3.0, 0, 1)));
    }
}
