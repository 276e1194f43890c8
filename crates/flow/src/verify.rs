//! Streamline tracing: fly many streamlines through a field and measure how close they come to
//! each singular agent. The tests use it to reproduce notes §2.1-§2.2; the station can use it
//! to check a scenario before flight.

use crate::field::{C64, Disc, Field, Mag};
use crate::newton::{NewtonOptions, invert};

/// How to trace.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceOptions {
    /// Step along each streamline in `phi`, metres (scaled by the uniform speed).
    pub step_m: f64,
    /// Start this far upstream of the first disc, metres (flow frame).
    pub upstream_m: f64,
    /// Stop this far downstream of the last disc, metres (flow frame).
    pub downstream_m: f64,
    /// A streamline is abandoned after this many consecutive Newton failures.
    pub max_consecutive_failures: usize,
    /// Inverse-map options.
    pub newton: NewtonOptions,
}

impl Default for TraceOptions {
    /// 5 mm steps, from 6 m upstream to 6 m downstream, give up after 50 failures in a row.
    fn default() -> Self {
        TraceOptions {
            step_m: 0.005,
            upstream_m: 6.0,
            downstream_m: 6.0,
            max_consecutive_failures: 50,
            newton: NewtonOptions::default(),
        }
    }
}

/// What tracing found.
#[derive(Debug, Clone, PartialEq)]
pub struct TraceReport {
    /// Streamlines traced.
    pub streamlines: usize,
    /// Points solved.
    pub points: usize,
    /// Newton failures over all streamlines.
    pub newton_failures: usize,
    /// Streamlines abandoned after repeated failures.
    pub abandoned: usize,
    /// Per disc: the smallest distance from its centre over every traced point, metres.
    pub closest: Vec<f64>,
}

impl TraceReport {
    /// Smallest `closest[h] - discs[h].radius` over discs, metres.
    pub fn worst_clearance(&self, discs: &[Disc]) -> f64 {
        self.closest
            .iter()
            .zip(discs)
            .map(|(c, d)| c - d.radius)
            .fold(f64::INFINITY, f64::min)
    }
}

/// Trace the streamlines `psi = psis[k]` (metres) of `field`, measuring distances to `discs`
/// (world frame; normally the singular agents the field was built from).
pub fn trace_streamlines(
    field: &Field,
    discs: &[Disc],
    psis: &[f64],
    opts: &TraceOptions,
) -> TraceReport {
    let centres: Vec<C64> = discs.iter().map(|d| field.to_frame(d.centre)).collect();
    let lo = field
        .bodies()
        .iter()
        .map(|b| b.centre.re - b.radius)
        .fold(0.0f64, f64::min)
        - opts.upstream_m;
    let hi = field
        .bodies()
        .iter()
        .map(|b| b.centre.re + b.radius)
        .fold(0.0f64, f64::max)
        + opts.downstream_m;
    let u = field.uniform_speed();
    let dphi = opts.step_m * u;
    let mut report = TraceReport {
        streamlines: psis.len(),
        points: 0,
        newton_failures: 0,
        abandoned: 0,
        closest: vec![f64::INFINITY; discs.len()],
    };
    for &psi in psis {
        // Far upstream f(Z) ~ U Z, so start from that guess.
        let w0 = C64::new(lo * u, psi);
        let Ok(first) = invert(field, w0, w0 / u, None, &opts.newton) else {
            report.newton_failures += 1;
            report.abandoned += 1;
            continue;
        };
        let (mut z, mut ev) = (first.z, first.eval);
        let mut phi = w0.re;
        let mut fails = 0;
        // phi grows without bound on a streamline caught by a doublet, so cap it too.
        let phi_end = (hi + opts.downstream_m) * u;
        while z.re < hi && phi < phi_end {
            phi += dphi;
            let w = C64::new(phi, psi);
            let mut start = z;
            let mut start_eval = Some(ev);
            if ev.df.norm_sqr() > 1e-12 {
                let guess = z + C64::new(w.re - ev.f.re, w.im - ev.f.im) / ev.df;
                let e = field.eval(guess);
                if e.margin_sq >= 0.0 {
                    start = guess;
                    start_eval = Some(e);
                }
            }
            match invert(field, w, start, start_eval, &opts.newton) {
                Ok(sol) => {
                    z = sol.z;
                    ev = sol.eval;
                    fails = 0;
                    report.points += 1;
                    for (c, best) in centres.iter().zip(report.closest.iter_mut()) {
                        *best = best.min((z - c).mag());
                    }
                }
                Err(_) => {
                    report.newton_failures += 1;
                    fails += 1;
                    if fails >= opts.max_consecutive_failures {
                        report.abandoned += 1;
                        break;
                    }
                }
            }
        }
    }
    report
}

/// `count` evenly spaced values from `lo` to `hi` inclusive.
pub fn linspace(lo: f64, hi: f64, count: usize) -> Vec<f64> {
    match count {
        0 => Vec::new(),
        1 => vec![lo],
        _ => (0..count)
            .map(|k| lo + (hi - lo) * k as f64 / (count - 1) as f64)
            .collect(),
    }
}
