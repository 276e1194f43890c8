//! `streamline check SCENARIO`: everything that can be known before take-off.

use std::io::Write;
use std::path::Path;
use std::time::Duration;

use anyhow::Result;
use streamline_flow::{AgentId, Certificate};
use streamline_station::config::Scenario;
use streamline_station::rehearse::{
    Closest, PlannerChoice, RehearseError, exclusion_radius, rehearse, written_params,
};

/// The Crazyflie id of a planner agent index (the planner numbers agents by their place in
/// the scenario), so nothing printed is a 0-based index.
fn cf_name(s: &Scenario, a: AgentId) -> String {
    s.agents()
        .get(a.0 as usize)
        .map_or_else(|| format!("agent #{}", a.0), |x| x.id.clone())
}

/// A certificate as it prints, its closest pair named by Crazyflie ids.
fn certificate_text(s: &Scenario, c: &Certificate) -> String {
    let text = c.to_string();
    match c.closest {
        Some((a, b)) => {
            let indices = format!("; closest pair {} and {}", a.0, b.0);
            match text.strip_suffix(&indices) {
                Some(head) => format!(
                    "{head}; closest pair {} and {}",
                    cf_name(s, a),
                    cf_name(s, b)
                ),
                None => text,
            }
        }
        None => text,
    }
}

/// Validate `path`, print the radio budget and the rehearsal's findings. Returns whether the
/// scenario may fly.
pub fn check(path: &Path, choice: PlannerChoice, out: &mut dyn Write) -> Result<bool> {
    let s = crate::load_scenario(path)?;
    let mut ok = true;
    writeln!(
        out,
        "{}: scenario {:?}, mode {}, {} agents in {} teams, {:.0} s",
        s.file(),
        s.name(),
        s.mode().name(),
        s.agents().len(),
        s.teams().len(),
        s.duration_s()
    )?;
    writeln!(out, "configuration: valid")?;
    // Everything the params phase will write, so nothing reaches a Crazyflie unannounced.
    writeln!(
        out,
        "parameters written to every Crazyflie before take-off:"
    )?;
    for p in written_params(&s) {
        let by = match (p.from_scenario, p.replaces) {
            (false, _) => "station".to_string(),
            (true, None) => "[params]".to_string(),
            (true, Some(v)) => format!("[params], override = true: replaces the station's {v}"),
        };
        writeln!(out, "  {} = {} ({by})", p.name, p.value)?;
    }
    if let Some(m) = s.mocap() {
        // The station validates the scheme; the whole URI is the mocap crate's grammar.
        match m.source.parse::<streamline_mocap::uri::SourceUri>() {
            Ok(u) => {
                let trackers: Vec<&str> = s
                    .agents()
                    .iter()
                    .filter_map(|a| s.fleet().get(&a.id))
                    .map(|cf| cf.rigid_body.as_str())
                    .collect();
                writeln!(
                    out,
                    "mocap (live flights): {u}, transform {}, trackers {}",
                    m.transform,
                    trackers.join(", ")
                )?;
            }
            Err(e) => {
                writeln!(out, "mocap (live flights): {e}  INVALID")?;
                ok = false;
            }
        }
    }

    writeln!(out, "radio budget (packets per second):")?;
    for b in &s.radio().budget {
        let verdict = if b.needed_pps <= b.capacity_pps {
            "ok"
        } else {
            ok = false;
            "OVER BUDGET"
        };
        writeln!(
            out,
            "  dongle {:<4} {} agents: setpoints {:.0} + polls {:.0} + broadcasts {:.0} + switches {:.0} = {:.0} of {:.0} ({:.0} %) {verdict}",
            b.dongle,
            b.agents,
            b.setpoint_pps,
            b.poll_pps,
            b.broadcast_pps,
            b.switch_pps,
            b.needed_pps,
            b.capacity_pps,
            100.0 * b.needed_pps / b.capacity_pps.max(1e-9),
        )?;
    }

    let dt = Duration::from_millis(10);
    match rehearse(&s, choice, dt) {
        Ok(r) => {
            writeln!(
                out,
                "rehearsal ({} planner, perfect tracking, {} ticks of {} ms, {:.1} s):",
                r.planner,
                r.ticks,
                dt.as_millis(),
                r.duration_s
            )?;
            if r.replans.is_empty() && r.sole.is_some() {
                writeln!(
                    out,
                    "  SOLE has no Theorem 1 certificate: the mesh, the clearances and the separations below decide"
                )?;
            } else if r.replans.is_empty() {
                writeln!(out, "  no replan issued a certificate")?;
            } else if !r.certificates_required
                && matches!(s.mode(), streamline_station::config::Mode::Sncf(_))
            {
                writeln!(
                    out,
                    "  certificates (the flow's own argument; the separation layer keeps the bounds, so the separations below decide):"
                )?;
            } else if !r.certificates_required {
                writeln!(
                    out,
                    "  certificates (informative: singular agents move, so Theorem 1 does not hold between replans; the separations below decide):"
                )?;
            }
            // Print every replan when there are few (SNCF); summarise per team when the field
            // is rebuilt every tick (TVNC, TVC).
            if r.replans.len() <= 12 {
                for rp in &r.replans {
                    writeln!(
                        out,
                        "  t = {:6.2} s  team {}: {}",
                        rp.t_s,
                        rp.team,
                        certificate_text(&s, &rp.certificate)
                    )?;
                }
            } else {
                let mut teams: Vec<&str> = r.replans.iter().map(|rp| rp.team.as_str()).collect();
                teams.dedup();
                teams.sort_unstable();
                teams.dedup();
                for team in teams {
                    let of_team: Vec<_> = r.replans.iter().filter(|rp| rp.team == team).collect();
                    let failed = of_team.iter().filter(|rp| !rp.certificate.passed).count();
                    let worst = of_team
                        .iter()
                        .filter(|rp| rp.certificate.agents >= 2)
                        .min_by(|a, b| {
                            a.certificate
                                .d_min_bound
                                .total_cmp(&b.certificate.d_min_bound)
                        });
                    writeln!(
                        out,
                        "  team {team}: {} replans, {} passed, {failed} failed",
                        of_team.len(),
                        of_team.len() - failed
                    )?;
                    if let Some(w) = worst {
                        writeln!(
                            out,
                            "    weakest at t = {:.2} s: {}",
                            w.t_s,
                            certificate_text(&s, &w.certificate)
                        )?;
                    }
                }
            }
            match &r.cooperative {
                Some(c) => writeln!(
                    out,
                    "  closest teammates: {:.3} m ({} and {} at {:.2} s), bound 2(eta + mu) = {:.3} m{}",
                    c.distance_m,
                    c.a,
                    c.b,
                    c.t_s,
                    r.required_m,
                    if c.distance_m + 1e-9 >= r.required_m {
                        ""
                    } else {
                        "  BELOW BOUND"
                    }
                )?,
                None => writeln!(out, "  closest teammates: no pair")?,
            }
            if let Some(c) = &r.cross_team {
                writeln!(
                    out,
                    "  closest agents of different teams: {:.3} m ({} and {} at {:.2} s), bound {:.3} m{}",
                    c.distance_m,
                    c.a,
                    c.b,
                    c.t_s,
                    r.required_m,
                    if c.distance_m + 1e-9 >= r.required_m {
                        ""
                    } else {
                        "  BELOW BOUND"
                    }
                )?;
            }
            if let Some(c) = &r.to_singular {
                writeln!(
                    out,
                    "  closest to an exclusion circle: {}{}",
                    exclusion_margin(c, exclusion_radius(s.mode())),
                    if c.distance_m >= 0.0 { "" } else { "  INSIDE" }
                )?;
            }
            if let Some(f) = &r.fence {
                writeln!(
                    out,
                    "  closest to the geofence: {:+.3} m ({} at {:.2} s){}",
                    f.margin_m,
                    f.agent,
                    f.t_s,
                    if f.margin_m >= 0.0 { "" } else { "  OUTSIDE" }
                )?;
            }
            match &r.layer {
                Some(l) => {
                    writeln!(out, "  separation layer: {}", layer_activity(l))?;
                    writeln!(
                        out,
                        "  separation layer spacing: {}",
                        spacing_text(
                            &streamline_station::separation::spacing(&s),
                            s.safety().eta_m
                        )
                    )?;
                }
                None => writeln!(
                    out,
                    "  separation layer: off (safety.separation_layer = false)"
                )?,
            }
            let missed: Vec<String> = r
                .goal_outcomes
                .iter()
                .filter(|g| g.reached_s.is_none() && g.blocked_by.is_none())
                .map(|g| g.agent.clone())
                .collect();
            let blocked: Vec<String> = r
                .goal_outcomes
                .iter()
                .filter_map(|g| {
                    g.blocked_by
                        .as_ref()
                        .map(|f| format!("{}'s inside {f}'s zone", g.agent))
                })
                .collect();
            let blocked = if blocked.is_empty() {
                String::new()
            } else {
                format!(
                    "; blocked by a failure, left on the zone's margin: {}",
                    blocked.join(", ")
                )
            };
            let last = r
                .goals
                .iter()
                .filter_map(|(_, t)| *t)
                .fold(0.0f64, f64::max);
            let reached = r.goals.iter().filter(|(_, t)| t.is_some()).count();
            if missed.is_empty() && reached == r.goals.len() {
                writeln!(out, "  goals: all {reached} reached by {last:.1} s")?;
            } else if missed.is_empty() {
                writeln!(
                    out,
                    "  goals: {reached} of {} reached by {last:.1} s{blocked}",
                    r.goals.len()
                )?;
            } else {
                writeln!(
                    out,
                    "  goals: NOT REACHED by {}{blocked}",
                    missed.join(", ")
                )?;
            }
            // Where each agent ends, so a user can see how far it stopped from its goal (a
            // SOLE grid line's end, an SNCF goal inside a failed agent's zone).
            for g in &r.goal_outcomes {
                writeln!(
                    out,
                    "    {} ends at [{:.3}, {:.3}], {:.3} m from its goal{}",
                    g.agent,
                    g.final_m[0],
                    g.final_m[1],
                    g.final_miss_m,
                    g.reached_s
                        .map_or(String::new(), |t| format!(", reached at {t:.1} s"))
                )?;
            }
            if let Some(d) = &r.sole {
                for c in &d.channels {
                    writeln!(
                        out,
                        "  SOLE channel {}: {} multigrid cycles ({} fine sweeps, {} levels), last update {:.1e} m (tolerance {:.0e}), residual {:.1e} m, smallest cell Jacobian {:.2e}",
                        c.channel,
                        c.iterations,
                        c.fine_sweeps,
                        c.levels,
                        c.max_update_m,
                        d.mesh_tolerance_m,
                        c.residual_m,
                        c.min_jacobian
                    )?;
                }
                writeln!(
                    out,
                    "  SOLE clearance: every agent's grid line at least {:.3} m from every obstacle (agent {}), required mu + eta = {:.3} m{}",
                    d.min_clearance_m,
                    d.min_clearance_agent
                        .map_or("-".to_string(), |a| cf_name(&s, a)),
                    d.required_clearance_m,
                    if d.min_clearance_m + 1e-9 >= d.required_clearance_m {
                        ""
                    } else {
                        "  TOO CLOSE"
                    }
                )?;
            } else {
                writeln!(out, "  Newton iterations at most {} per tick", r.newton_max)?;
            }
            if !r.warnings.is_empty() {
                let w: Vec<String> = r
                    .warnings
                    .iter()
                    .map(|(k, n)| format!("{k} x{n}"))
                    .collect();
                writeln!(out, "  planner warnings: {}", w.join(", "))?;
            }
            ok &= r.may_fly();
        }
        Err(RehearseError::Unsupported(m)) => {
            writeln!(out, "rehearsal: not available for mode {m} yet")?;
            ok = false;
        }
        Err(e) => {
            writeln!(out, "rehearsal failed: {e}")?;
            ok = false;
        }
    }
    writeln!(
        out,
        "{}",
        if ok {
            "verdict: may fly"
        } else {
            "verdict: MUST NOT FLY (see above)"
        }
    )?;
    Ok(ok)
}

/// "cf6 0.065 m outside cf4's 0.40 m exclusion circle at 7.73 s": `c` is measured past the
/// circle's edge (negative inside), not to its centre, so the line says whose circle and how
/// large it is.
pub(crate) fn exclusion_margin(c: &Closest, radius_m: f64) -> String {
    let side = if c.distance_m >= 0.0 {
        "outside"
    } else {
        "inside"
    };
    format!(
        "{} {:.3} m {side} {}'s {radius_m:.2} m exclusion circle at {:.2} s",
        c.a,
        c.distance_m.abs(),
        c.b,
        c.t_s
    )
}

/// "changed velocities on 19 of 2521 ticks (cf1), largest change 0.007 m/s, 0 ticks
/// infeasible": what the separation layer did, for `check` and `fly`.
/// How far apart the layer keeps healthy references, and what that means for a failure
/// beside a teammate.
pub(crate) fn spacing_text(sp: &streamline_station::separation::Spacing, eta: f64) -> String {
    match (&sp.respace_m, &sp.capped_by) {
        (None, _) => format!(
            "healthy references kept {:.3} m apart (2(eta + mu) + 2 layer_margin_m; no re-spacing for failures)",
            sp.distance_m
        ),
        (Some(r), None) => format!(
            "healthy references kept {:.3} m apart (Delta + eta = {r:.3} m: a failure beside a teammate leaves it at most eta = {eta:.3} m inside the new zone)",
            sp.distance_m
        ),
        (Some(r), Some((a, b, d))) => format!(
            "healthy references kept {:.3} m apart (Delta + eta = {r:.3} m, capped by {a} and {b}, whose starts or goals are {d:.3} m apart: a failure beside a teammate may leave it up to {:.3} m inside the new zone)",
            sp.distance_m,
            r - sp.distance_m + eta
        ),
    }
}

pub(crate) fn layer_activity(l: &streamline_station::separation::LayerSummary) -> String {
    format!(
        "changed velocities on {} of {} ticks{}, largest change {:.3} m/s, {} ticks infeasible",
        l.ticks_active,
        l.ticks,
        if l.agents_affected.is_empty() {
            String::new()
        } else {
            format!(" ({})", l.agents_affected.join(", "))
        },
        l.largest_change_mps,
        l.ticks_infeasible
    )
}
