//! Theorem 1 of the paper as a number a user can read.
//!
//! Between replans the field is fixed and every agent of the team advances `phi` at the same
//! rate, so the team moves as a rigid body in the `(phi, psi)` plane: pairwise distances there
//! never change, and their minimum is the `r_min,0` of the last replan. The map from the world
//! to that plane stretches lengths by `|f'|`, so along any path that stays where `|f'|^2 <=
//! zeta_max`, a world distance `d` becomes at most `sqrt(zeta_max) d`. Hence
//! `d_min >= r_min,0 / sqrt(zeta_max)`, and the team is collision-free if that bound is at
//! least `2 (eta + mu)` (tracking error `eta`, agent radius `mu`).
//!
//! `|f'|` is analytic outside the discs and tends to the uniform speed far away, so its maximum
//! over the flown region sits on the exclusion circles (notes §2.6). We sample every circle
//! (`samples_per_circle` points, then refine the best one by golden-section search), and take
//! the uniform speed as a floor.
//!
//! Caveat, stated rather than hidden: the stretch argument needs a path between the two agents
//! that stays outside the discs. Two agents whose straight segment crosses a disc are connected
//! by a detour at most `pi/2` longer, which the bound does not include; in practice such agents
//! sit on opposite sides of a body, at least one body diameter apart. The property test in
//! `tests/` checks the bound against the measured `d_min` of whole SNCF runs.

use crate::field::{ExclusionModel, Field, Mag};
use crate::geom::closest_pair;
use crate::planner::AgentId;
use num_complex::Complex64;
use std::fmt;

/// How to evaluate the certificate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CertificateOptions {
    /// Points sampled on each exclusion circle before refinement.
    pub samples_per_circle: usize,
}

impl Default for CertificateOptions {
    /// 128 samples per circle.
    fn default() -> Self {
        CertificateOptions {
            samples_per_circle: 128,
        }
    }
}

/// The Theorem 1 check at one replan.
#[derive(Debug, Clone, PartialEq)]
pub struct Certificate {
    /// Agents in the rigid formation (flow phase).
    pub agents: usize,
    /// `r_min,0`: smallest pairwise distance in the `(phi, psi)` plane, metres (`+inf` with
    /// fewer than two agents).
    pub r_min0: f64,
    /// The pair achieving `r_min,0`.
    pub closest: Option<(AgentId, AgentId)>,
    /// `zeta_max = max |f'|^2` over the exclusion circles (at least the uniform speed squared),
    /// dimensionless.
    pub zeta_max: f64,
    /// Body index (into `Field::bodies`) where `zeta_max` is attained, if any body.
    pub zeta_body: Option<usize>,
    /// `r_min,0 / sqrt(zeta_max)`, metres: the guaranteed planned separation until the next
    /// replan.
    pub d_min_bound: f64,
    /// Tracking error bound `eta`, metres.
    pub eta: f64,
    /// Agent radius `mu`, metres.
    pub mu: f64,
    /// `2 (eta + mu)`, metres.
    pub required: f64,
    /// `d_min_bound >= required`.
    pub passed: bool,
}

impl fmt::Display for Certificate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let verdict = if self.passed { "PASS" } else { "FAIL" };
        write!(
            f,
            "Theorem 1 {verdict}: {} agents, r_min0 = {:.4} m, zeta_max = {:.4}, \
             d_min >= {:.4} m vs 2(eta + mu) = 2({:.3} + {:.3}) = {:.4} m",
            self.agents,
            self.r_min0,
            self.zeta_max,
            self.d_min_bound,
            self.eta,
            self.mu,
            self.required,
        )?;
        if let Some((a, b)) = self.closest {
            write!(f, "; closest pair {} and {}", a.0, b.0)?;
        }
        Ok(())
    }
}

/// `max |f'|^2` over the exclusion circles and where; the uniform speed squared with no body.
pub fn zeta_max(field: &Field, opts: &CertificateOptions) -> (f64, Option<usize>) {
    let k = opts.samples_per_circle.max(8);
    let exact_local = field_uses_local(field);
    let df = |h: usize, a: f64| -> f64 {
        if exact_local {
            field.df_on_circle(h, a).mag()
        } else {
            let b = &field.bodies()[h];
            field
                .eval(b.centre + Complex64::from_polar(b.radius, a))
                .df
                .mag()
        }
    };
    let mut best = field.uniform_speed();
    let mut best_at: Option<(usize, f64)> = None;
    let step = std::f64::consts::TAU / k as f64;
    for h in 0..field.bodies().len() {
        for i in 0..k {
            let a = i as f64 * step;
            let v = df(h, a);
            if v > best {
                best = v;
                best_at = Some((h, a));
            }
        }
    }
    if let Some((h, a)) = best_at {
        // Golden-section search for the peak between the neighbouring samples.
        let g = (5f64.sqrt() - 1.0) / 2.0;
        let (mut lo, mut hi) = (a - step, a + step);
        let mut x1 = hi - g * (hi - lo);
        let mut x2 = lo + g * (hi - lo);
        let (mut f1, mut f2) = (df(h, x1), df(h, x2));
        for _ in 0..40 {
            if f1 > f2 {
                hi = x2;
                x2 = x1;
                f2 = f1;
                x1 = hi - g * (hi - lo);
                f1 = df(h, x1);
            } else {
                lo = x1;
                x1 = x2;
                f1 = f2;
                x2 = lo + g * (hi - lo);
                f2 = df(h, x2);
            }
        }
        best = best.max(f1).max(f2);
    }
    (best * best, best_at.map(|(h, _)| h))
}

fn field_uses_local(field: &Field) -> bool {
    // The local expansion is complete only when every body carries its images.
    field.bodies().len() <= 1 || field_model_is_images(field)
}

fn field_model_is_images(field: &Field) -> bool {
    field.model() == ExclusionModel::CircleTheorem
}

/// The certificate for a formation at `(phi, psi)` points `ws` (metres) with ids `ids`.
pub fn certify(
    field: &Field,
    ws: &[Complex64],
    ids: &[AgentId],
    eta: f64,
    mu: f64,
    opts: &CertificateOptions,
) -> Certificate {
    let (r_min0, closest) = match closest_pair(ws) {
        Some((d, i, j)) => (d, ids.get(i).copied().zip(ids.get(j).copied())),
        None => (f64::INFINITY, None),
    };
    let (zeta, zeta_body) = zeta_max(field, opts);
    let d_min_bound = r_min0 / zeta.sqrt();
    let required = 2.0 * (eta + mu);
    Certificate {
        agents: ws.len(),
        r_min0,
        closest,
        zeta_max: zeta,
        zeta_body,
        d_min_bound,
        eta,
        mu,
        required,
        passed: d_min_bound >= required,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::{Disc, FieldOptions};

    #[test]
    fn one_cylinder_gives_zeta_four() {
        let field = Field::build(
            0.7,
            &[Disc {
                centre: Complex64::new(1.0, 1.0),
                radius: 0.4,
            }],
            &FieldOptions::default(),
        )
        .unwrap();
        let (z, body) = zeta_max(&field, &CertificateOptions::default());
        assert!((z - 4.0).abs() < 1e-12, "{z}");
        assert_eq!(body, Some(0));
        let ws = [Complex64::new(0.0, 0.0), Complex64::new(0.0, 0.6)];
        let c = certify(
            &field,
            &ws,
            &[AgentId(1), AgentId(2)],
            0.05,
            0.05,
            &Default::default(),
        );
        assert!((c.d_min_bound - 0.3).abs() < 1e-9);
        assert!(c.passed, "0.3 m >= 0.2 m");
        let text = c.to_string();
        assert!(
            text.contains("PASS") && text.contains("r_min0 = 0.6000"),
            "{text}"
        );
        let tight = certify(
            &field,
            &ws,
            &[AgentId(1), AgentId(2)],
            0.1,
            0.1,
            &Default::default(),
        );
        assert!(!tight.passed && tight.to_string().contains("FAIL"));
    }

    #[test]
    fn close_pair_has_a_larger_peak_than_one_cylinder() {
        let discs = [
            Disc {
                centre: Complex64::new(0.0, 0.0),
                radius: 0.4,
            },
            Disc {
                centre: Complex64::new(0.0, 0.9),
                radius: 0.4,
            },
        ];
        let field = Field::build(0.0, &discs, &FieldOptions::default()).unwrap();
        let (z, _) = zeta_max(&field, &CertificateOptions::default());
        // The gap accelerates the flow well beyond the single-cylinder 2.
        assert!(z > 4.5, "{z}");
        // Direct evaluation on a fine ring agrees with the local expansion.
        let mut direct: f64 = 0.0;
        for b in field.bodies() {
            for i in 0..4000 {
                let a = i as f64 * std::f64::consts::TAU / 4000.0;
                direct = direct.max(
                    field
                        .eval(b.centre + Complex64::from_polar(0.4, a))
                        .df
                        .mag(),
                );
            }
        }
        assert!(
            (direct * direct - z).abs() / z < 1e-3,
            "{} vs {z}",
            direct * direct
        );
    }

    #[test]
    fn lone_agent_has_infinite_bound() {
        let field = Field::build(0.0, &[], &FieldOptions::default()).unwrap();
        let c = certify(
            &field,
            &[Complex64::new(0.0, 0.0)],
            &[AgentId(1)],
            0.05,
            0.05,
            &Default::default(),
        );
        assert_eq!(c.zeta_max, 1.0);
        assert!(c.r_min0.is_infinite() && c.passed);
    }
}
