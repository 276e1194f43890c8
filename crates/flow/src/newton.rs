//! The inverse map `Z = f^{-1}(w)`: damped Newton, warm-started on the exterior branch.
//!
//! `f` is two-to-one near each body (the exterior and the interior of every circle map onto the
//! same `w` values), so *which* root Newton finds depends on where it starts. Starting from the
//! agent's previous position (outside every disc) and refusing any step that lands inside a
//! disc keeps the iteration on the exterior branch. A step cap stops one ill-conditioned step
//! (near a stagnation point `f' ~ 0`) from jumping across a body; halving the step until the
//! residual drops is the damping. If the iteration cap is reached the caller gets
//! [`NewtonError::NotConverged`], never a best guess.

use crate::farfield::Evaluate;
use crate::field::{C64, Eval, Field, Mag};
use thiserror::Error;

/// Tolerances and caps of the inverse map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NewtonOptions {
    /// Converged when `|f(Z) - w| <= tolerance`, metres in the `(phi, psi)` plane.
    pub tolerance: f64,
    /// Newton iterations allowed (each one evaluation of `f` and `f'` plus any halvings).
    pub max_iterations: u32,
    /// Longest step in `Z`, metres; keep it below the smallest exclusion radius.
    pub step_cap: f64,
    /// Step halvings allowed inside one iteration before giving up.
    pub max_halvings: u32,
}

impl Default for NewtonOptions {
    /// `1e-7` m tolerance (a tenth of a micrometre: below the float32 resolution of a
    /// Crazyflie position setpoint at metre scale), 50 iterations, 0.1 m step cap, 30 halvings.
    fn default() -> Self {
        NewtonOptions {
            tolerance: 1e-7,
            max_iterations: 50,
            step_cap: 0.1,
            max_halvings: 30,
        }
    }
}

/// The inverse map failed.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum NewtonError {
    /// No point within tolerance was found.
    #[error("inverse map did not converge: {iterations} iterations, residual {residual:e} m")]
    NotConverged {
        /// Iterations spent.
        iterations: u32,
        /// `|f(Z) - w|` at the last accepted point, metres.
        residual: f64,
    },
}

/// A converged inverse.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solution {
    /// The point, metres, flow frame.
    pub z: C64,
    /// `f`, `f'` and disc margin at `z`.
    pub eval: Eval,
    /// Newton iterations used (0 when the start already met the tolerance).
    pub iterations: u32,
}

/// Solve `f(Z) = w` from `start` (flow frame). `start_eval` may carry `field.eval(start)` when
/// the caller has it, to save one evaluation.
pub fn invert(
    field: &Field,
    w: C64,
    start: C64,
    start_eval: Option<Eval>,
    opts: &NewtonOptions,
) -> Result<Solution, NewtonError> {
    invert_with(field, w, start, start_eval, opts)
}

/// [`invert`] with any evaluator of the field (the exact [`Field`] or a
/// [`FastEval`](crate::farfield::FastEval)).
pub fn invert_with<E: Evaluate + ?Sized>(
    field: &E,
    w: C64,
    start: C64,
    start_eval: Option<Eval>,
    opts: &NewtonOptions,
) -> Result<Solution, NewtonError> {
    let mut z = start;
    let mut e = start_eval.unwrap_or_else(|| field.eval(z));
    let mut residual = (w - e.f).mag();
    if !residual.is_finite() {
        return Err(NewtonError::NotConverged {
            iterations: 0,
            residual,
        });
    }
    let mut iterations = 0;
    while iterations < opts.max_iterations {
        if residual <= opts.tolerance {
            return Ok(Solution {
                z,
                eval: e,
                iterations,
            });
        }
        iterations += 1;
        let dfn = e.df.norm_sqr();
        if dfn == 0.0 || !dfn.is_finite() {
            break;
        }
        let mut step = (w - e.f) / e.df;
        let len = step.mag();
        if len > opts.step_cap {
            step *= opts.step_cap / len;
        }
        let mut accepted = false;
        for _ in 0..=opts.max_halvings {
            let zn = z + step;
            let en = field.eval(zn);
            let rn = (w - en.f).mag();
            // Outside every disc (up to the check tolerance) and better: take it.
            if en.margin_sq >= 0.0 && rn < residual {
                z = zn;
                e = en;
                residual = rn;
                accepted = true;
                break;
            }
            step *= 0.5;
        }
        if !accepted {
            break;
        }
    }
    if residual <= opts.tolerance {
        return Ok(Solution {
            z,
            eval: e,
            iterations,
        });
    }
    Err(NewtonError::NotConverged {
        iterations,
        residual,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::{Disc, FieldOptions};

    fn cylinder() -> Field {
        Field::build(
            0.0,
            &[Disc {
                centre: C64::new(0.0, 0.0),
                radius: 0.4,
            }],
            &FieldOptions::default(),
        )
        .unwrap()
    }

    #[test]
    fn finds_the_exterior_root() {
        let field = cylinder();
        let target = C64::new(0.1, 0.75);
        let w = field.eval(target).f;
        let s = invert(
            &field,
            w,
            C64::new(-0.5, 0.9),
            None,
            &NewtonOptions::default(),
        )
        .unwrap();
        assert!((s.z - target).mag() < 1e-8, "{}", s.z);
        assert!(s.iterations > 0);
        // The interior root with the same w (0.16 / target) is never returned.
        let interior = C64::new(0.16, 0.0) / target;
        assert!((field.eval(interior).f - w).mag() < 1e-12);
    }

    #[test]
    fn stagnation_streamline_does_not_converge() {
        // psi = 0 straight at the front stagnation point: past phi = -0.8 there is no exterior
        // root on the real axis, and Newton started on the axis cannot leave it.
        let field = cylinder();
        let err = invert(
            &field,
            C64::new(-0.7, 0.0),
            C64::new(-0.5, 0.0),
            None,
            &NewtonOptions::default(),
        )
        .unwrap_err();
        let NewtonError::NotConverged {
            iterations,
            residual,
        } = err;
        assert!(iterations > 0 && residual > 1e-3, "{err}");
    }

    #[test]
    fn start_already_converged_costs_nothing() {
        let field = cylinder();
        let z = C64::new(2.0, 1.0);
        let s = invert(&field, field.eval(z).f, z, None, &NewtonOptions::default()).unwrap();
        assert_eq!(s.iterations, 0);
        assert_eq!(s.z, z);
    }
}
