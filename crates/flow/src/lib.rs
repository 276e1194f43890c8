//! `streamline-flow`: the flow-field planner (pure, deterministic, no IO).
//!
//! Placeholder crate documentation: the analytic modes are documented where they live. The
//! numerical SOLE machinery (obstacle-laden arenas meshed into channels) is in [`sole`].

pub mod sole;
