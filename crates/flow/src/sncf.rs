//! SNCF: stationary non-concurrent failures (Algorithm 2).
//!
//! One healthy team flies a constant bulk direction `theta`. The station reports failed agents
//! as singular agents; the planner latches each one at the position it had when it was first
//! reported (a failed agent is assumed to stay inside its cylinder, Assumption 2) and rebuilds
//! the field only when the failed set changes. In between, the field is fixed, the formation is
//! rigid in the `(phi, psi)` plane, and the certificate of the last replan holds.

use crate::field::{Disc, Field};
use crate::planner::{
    AgentId, Mode, Phase, Plan, PlanError, PlanInput, Planner, TeamId, Warning, validate,
};
use crate::team::{FlowConfig, TeamFlow};
use streamline_core::Timestamp;

/// The SNCF planner.
#[derive(Debug, Clone)]
pub struct SncfPlanner {
    cfg: FlowConfig,
    theta: f64,
    team: Option<TeamFlow>,
    /// Failed agents, latched where they failed, sorted by id.
    failed: Vec<(AgentId, Disc)>,
    last: Option<Timestamp>,
    /// Whether the certificate of the last replan passed.
    proven: bool,
}

impl SncfPlanner {
    /// A planner flying bulk direction `theta_rad` (radians, world frame, counter-clockwise
    /// from +x).
    pub fn new(cfg: FlowConfig, theta_rad: f64) -> Self {
        SncfPlanner {
            cfg,
            theta: theta_rad,
            team: None,
            failed: Vec::new(),
            last: None,
            proven: false,
        }
    }

    /// The settings.
    pub fn config(&self) -> &FlowConfig {
        &self.cfg
    }

    /// The current field, once built.
    pub fn field(&self) -> Option<&Field> {
        self.team.as_ref().and_then(|t| t.field.as_ref())
    }

    /// The fast evaluation's cells for the current field, once a steady tick has built them.
    pub fn fast_field(&self) -> Option<&crate::farfield::FastField> {
        self.team.as_ref().and_then(|t| t.fast.as_ref())
    }

    /// Failed agents and the discs they were latched at (world frame).
    pub fn failed(&self) -> &[(AgentId, Disc)] {
        &self.failed
    }
}

/// `dt` of this tick, seconds, clamped to `max_dt`; zero on the first tick.
pub(crate) fn step_dt(
    last: &mut Option<Timestamp>,
    now: Timestamp,
    max_dt: f64,
) -> Result<f64, PlanError> {
    let dt = match *last {
        None => 0.0,
        Some(prev) if now < prev => {
            return Err(PlanError::TimeWentBackwards {
                now,
                previous: prev,
            });
        }
        Some(prev) => (now - prev).as_secs_f64().min(max_dt.max(0.0)),
    };
    *last = Some(now);
    Ok(dt)
}

impl Planner for SncfPlanner {
    fn mode(&self) -> Mode {
        Mode::Sncf
    }

    fn tick(&mut self, input: &PlanInput<'_>, out: &mut Plan) -> Result<(), PlanError> {
        validate(input)?;
        let [team_in] = input.teams else {
            return Err(PlanError::TeamCount {
                mode: Mode::Sncf,
                expected: "1",
                got: input.teams.len(),
            });
        };
        let mut last = self.last;
        let dt = step_dt(&mut last, input.now, self.cfg.max_dt_s)?;
        self.last = last;
        out.now = input.now;
        out.setpoints.clear();
        out.diagnostics.mode = Mode::Sncf;
        out.diagnostics.teams.clear();
        out.diagnostics.warnings.clear();
        let warnings = &mut out.diagnostics.warnings;

        let team = self.team.get_or_insert_with(|| TeamFlow::new(team_in.id));
        if team.id != team_in.id {
            *team = TeamFlow::new(team_in.id);
        }
        team.diag.replanned = false;
        team.diag.certificate = None;
        let added = team.sync(team_in.agents, self.cfg.tracking_error_m, warnings);

        // Latch new failures where they are now; forget agents no longer reported as failed.
        let mut failed: Vec<(AgentId, Disc)> = input
            .singular
            .iter()
            .map(|s| {
                // `self.failed` is sorted by id: the first entry with this id, by bisection.
                let at = self.failed.partition_point(|(id, _)| *id < s.id);
                let latched = self.failed.get(at).filter(|(id, _)| *id == s.id);
                let disc = match latched {
                    Some((_, d)) => Disc {
                        radius: s.radius,
                        ..*d
                    },
                    None => Disc {
                        centre: s.position.xy(),
                        radius: s.radius,
                    },
                };
                (s.id, disc)
            })
            .collect();
        failed.sort_by_key(|(id, _)| *id);
        let changed = failed != self.failed || team.field.is_none();
        self.failed = failed;

        if changed {
            let discs: Vec<Disc> = self.failed.iter().map(|(_, d)| *d).collect();
            match Field::build(self.theta, &discs, &self.cfg.field) {
                Ok(field) => {
                    report_merges(team.id, &field, &self.failed, warnings);
                    team.remap(field, &self.cfg, None, warnings);
                }
                Err(e) => warnings.push(Warning::FieldFailed {
                    team: team.id,
                    error: e,
                }),
            }
        } else if added || team.escape_done(&self.cfg) {
            if let Some(field) = team.field.take() {
                team.remap(field, &self.cfg, None, warnings);
            }
        }
        team.advance_escapes(dt, &self.cfg);
        if team.field.is_some() {
            team.advance_flow(dt, &self.cfg, warnings);
        }
        team.diag.beta = true;
        team.diag.theta_rad = self.theta;
        team.emit(&mut out.setpoints);
        out.diagnostics.teams.push(team.diag.clone());
        // Theorem 1 proves the planned separation while the last certificate passed and every
        // agent is in the formation; otherwise the run-time monitor watches.
        if let Some(c) = &team.diag.certificate {
            self.proven = c.passed;
        }
        if !self.proven || out.setpoints.iter().any(|s| s.phase != Phase::Flow) {
            crate::tv::monitor(
                &out.setpoints,
                input.singular,
                &self.cfg,
                &mut out.diagnostics.warnings,
            );
        }
        Ok(())
    }
}

pub(crate) fn report_merges(
    team: TeamId,
    field: &Field,
    ids: &[(AgentId, Disc)],
    warnings: &mut Vec<Warning>,
) {
    for b in field.bodies().iter().filter(|b| b.members.len() > 1) {
        warnings.push(Warning::Merged {
            team,
            agents: b
                .members
                .iter()
                .filter_map(|&m| ids.get(m).map(|(id, _)| *id))
                .collect(),
            radius: b.radius,
        });
    }
}
