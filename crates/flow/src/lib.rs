//! `streamline-flow`: the fluid-flow planner of Streamline (Uppaluru, Ghufran, Rastgoftar,
//! "Multi-Agent Coordination Fluid Flow Modeling and Experimental Evaluation"), with the fixes
//! listed in `shared/docs/flow-planner-notes.md`.
//!
//! Cooperative agents are particles of an ideal 2-D flow; every agent the team must avoid is a
//! *singular* agent whose exclusion disc the flow wraps. Each tick an agent's planned position
//! is mapped to the planning plane `(phi, psi) = f(Z)`, advanced along its streamline
//! (`phi += r dt`, `psi` kept), and mapped back by Newton's method. The crate is pure: no IO,
//! no clock (time is the `now` of each [`PlanInput`]), and deterministic (same inputs, same
//! bits).
//!
//! - [`field`]: the potential `f`, its derivative and the circle-theorem images that keep every
//!   exclusion circle a streamline when there are several singular agents.
//! - [`farfield`]: fast evaluation of a fixed field (local expansions of distant bodies per
//!   grid cell, with a rigorous truncation bound), used by the steady tick.
//! - [`newton`]: the inverse map with its options and [`NewtonError::NotConverged`].
//! - [`certificate`]: Theorem 1 as readable numbers.
//! - [`planner`]: the [`Planner`] trait and its input/output types, shared by every mode.
//! - [`SncfPlanner`], [`TvncPlanner`], [`TvcPlanner`]: Algorithms 2, 3 and 4.
//! - [`verify`]: streamline tracing, used by the tests to measure clearances.
//! - [`sole`]: the numerical mode: obstacles, channels, the Winslow mesh by multigrid, the
//!   smooth map and its inverse, clearance certificates.
//! - [`SolePlanner`]: Algorithm 5, the numerical mode behind the [`Planner`] trait.
//! - [`shaping`]: the acceleration-limited reference a vehicle can fly, between a plan and
//!   the setpoints.
//! - [`OrcaPlanner`]: the ORCA baseline (through `dodgy_2d`) behind the same [`Planner`] trait.
//! - [`safety`]: the separation layer under any planner (barrier certificates, a small QP).
//!
//! Positions are 3-D, metres, world frame, z up. The flow acts on x and y; each agent keeps the
//! altitude it had when it entered the plan (the paper flies at constant altitude).
//!
//! ```
//! use streamline_core::Timestamp;
//! use streamline_flow::{
//!     AgentId, FlowConfig, Plan, PlanInput, Planner, Point3, SingularAgent, SncfPlanner,
//!     TeamAgent, TeamId, TeamInput,
//! };
//!
//! let mut planner = SncfPlanner::new(FlowConfig::default(), 0.0);
//! let agents = [TeamAgent {
//!     id: AgentId(1),
//!     position: Point3::new(-2.0, 0.3, 1.0),
//!     goal: Point3::new(2.0, 0.3, 1.0),
//! }];
//! let failed = [SingularAgent { id: AgentId(4), position: Point3::new(0.0, 0.0, 1.0), radius: 0.4 , velocity: Point3::new(0.0, 0.0, 0.0)}];
//! let teams = [TeamInput { id: TeamId(1), agents: &agents }];
//! let mut plan = Plan::new(planner.mode());
//! for k in 0..200u64 {
//!     let input = PlanInput { now: Timestamp::from_millis(10 * k), teams: &teams, singular: &failed };
//!     planner.tick(&input, &mut plan).unwrap();
//! }
//! let p = plan.setpoints[0].position;
//! assert!(p.x > -1.5 && (p.x.powi(2) + p.y.powi(2)).sqrt() >= 0.4 - 1e-3);
//! println!("{}", plan.diagnostics.teams[0].certificate.is_none());
//! ```

pub mod certificate;
pub mod farfield;
pub mod field;
pub mod geom;
pub mod newton;
pub mod orca;
pub mod planner;
pub mod safety;
pub mod shaping;
pub mod sncf;
pub mod sole;
pub mod team;
pub mod tv;
pub mod verify;

pub use certificate::{Certificate, CertificateOptions};
pub use farfield::{FarFieldOptions, FastField};
pub use field::{C64, Disc, ExclusionModel, Field, FieldError, FieldOptions};
pub use geom::Point3;
pub use newton::{NewtonError, NewtonOptions};
pub use orca::{OrcaOptions, OrcaPlanner, SingularMotion};
pub use planner::{
    AgentId, Diagnostics, Mode, Phase, Plan, PlanError, PlanInput, Planner, Setpoint,
    SingularAgent, TeamAgent, TeamDiagnostics, TeamId, TeamInput, Warning,
};
pub use safety::{
    Adjustment, BodyKind, LayerStats, SafeVelocity, SafetyBody, SafetyError, SafetyLayer,
    SafetyOptions,
};
pub use shaping::{Reference, Shaper, ShapingOptions};
pub use sncf::SncfPlanner;
pub use sole::{SoleDiagnostics, SolePlanner};
pub use team::FlowConfig;
pub use tv::{BetaRule, GoalOptions, TvcOptions, TvcPlanner, TvncPlanner};
