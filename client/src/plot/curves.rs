//! Learning curves: losses, the critic's terms, the update's diagnostics and success
//! against updates, of one job or several.
use std::path::Path;

use ciql_proto::v1 as pb;
use plotters::prelude::*;

use super::*;

/// A job's learning curves, from its events: the losses of each progress event, every
/// screening and every re-test, against updates.
#[derive(Debug, Clone, Default)]
pub struct Curves {
    pub name: String,
    pub losses: Vec<(u64, pb::UpdateLosses)>,
    /// Screenings (and the periodic evaluations of older jobs).
    pub screenings: Vec<(u64, pb::Evaluation)>,
    pub tests: Vec<(u64, pb::Evaluation)>,
}

impl Curves {
    pub fn from_events(name: &str, events: &[pb::JobEvent]) -> Self {
        use pb::job_event::Body;
        let mut c = Curves { name: name.to_owned(), ..Curves::default() };
        for e in events {
            match &e.body {
                Some(Body::Progress(p)) => {
                    if let Some(l) = p.losses {
                        c.losses.push((p.step, l));
                    }
                }
                Some(Body::Screened(s)) => c.screenings.extend(s.evaluation.map(|e| (s.step, e))),
                Some(Body::Evaluated(s)) => c.screenings.extend(s.evaluation.map(|e| (s.step, e))),
                Some(Body::Tested(t)) => c.tests.extend(t.evaluation.map(|e| (t.step, e))),
                _ => {}
            }
        }
        // A resumed job repeats the updates after its last saved run: keep the newest.
        newest_per_step(&mut c.losses);
        newest_per_step(&mut c.screenings);
        newest_per_step(&mut c.tests);
        c
    }

    pub(super) fn last_step(&self) -> u64 {
        let steps = self.losses.iter().map(|p| p.0);
        steps
            .chain(self.screenings.iter().map(|p| p.0))
            .chain(self.tests.iter().map(|p| p.0))
            .max()
            .unwrap_or(0)
    }
}

/// Keeps the last of the points recorded at each step, in step order.
fn newest_per_step<T>(series: &mut Vec<(u64, T)>) {
    series.reverse();
    let mut seen = std::collections::HashSet::new();
    series.retain(|(step, _)| seen.insert(*step));
    series.sort_by_key(|(step, _)| *step);
}

/// Learning curves of one or more jobs in one PNG: the critic and actor losses, the named
/// terms of the critic's objective (one job), and success against updates: screening (lift
/// criterion, the selection score) and re-tests (grasp), each point with its 95% Wilson
/// interval.
pub fn learning_curves(path: &Path, jobs: &[Curves], title: &str) -> anyhow::Result<()> {
    let one = jobs.len() == 1;
    let panels = 3 + DIAGNOSTIC_PANELS;
    render(path, (1200, 360 * panels as u32 + 50), |root| {
        let (top, body) = root.split_vertically(50);
        top.titled(title, ("sans-serif", 26)).map_err(err)?;
        let areas = body.split_evenly((panels, 1));
        let x_max = jobs.iter().map(Curves::last_step).max().unwrap_or(1);
        let loss = |c: &Curves, f: fn(&pb::UpdateLosses) -> f64| -> Vec<(f64, f64)> {
            c.losses.iter().map(|(s, l)| (*s as f64, f(l))).collect()
        };
        let named = |i: usize, what: &str| {
            if one { what.to_owned() } else { format!("{} {what}", jobs[i].name) }
        };
        let mut critic = Vec::new();
        let mut actor = Vec::new();
        for (i, c) in jobs.iter().enumerate() {
            critic.push((named(i, "critic loss"), series_colour(i), loss(c, |l| l.critic_loss)));
            actor.push((
                named(i, "actor loss"),
                series_colour(if one { 1 } else { i }),
                loss(c, |l| l.actor_loss),
            ));
        }
        if one {
            critic.append(&mut actor);
            line_panel(&areas[0], "losses", "loss", x_max, &critic)?;
            let c = &jobs[0];
            let terms: Vec<Series> = [
                ("expert term", loss(c, |l| l.expert_term)),
                ("value term", loss(c, |l| l.value_term)),
                ("chi-square term", loss(c, |l| l.chi2_term)),
                ("noise term", loss(c, |l| l.noise_term)),
            ]
            .into_iter()
            .enumerate()
            .map(|(i, (label, points))| (label.to_owned(), series_colour(i + 2), points))
            .collect();
            line_panel(&areas[1], "terms of the critic's objective", "value", x_max, &terms)?;
        } else {
            line_panel(&areas[0], "critic loss", "loss", x_max, &critic)?;
            line_panel(&areas[1], "actor loss", "loss", x_max, &actor)?;
        }
        diagnostic_panels(&areas[2..2 + DIAGNOSTIC_PANELS], jobs, x_max)?;
        let area = &areas[panels - 1];
        let mut chart = ChartBuilder::on(area)
            .caption("success (95% Wilson intervals)", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(70)
            .build_cartesian_2d(0f64..(x_max.max(1) as f64), 0f64..100f64)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("updates")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_desc("success (%)")
            .draw()
            .map_err(err)?;
        for (i, c) in jobs.iter().enumerate() {
            let colour = series_colour(i);
            let lift: Vec<(f64, f64, f64, f64)> = c
                .screenings
                .iter()
                .map(|(s, e)| {
                    (
                        *s as f64,
                        100.0 * e.lift_ci95_low,
                        100.0 * e.lift_success_rate,
                        100.0 * e.lift_ci95_high,
                    )
                })
                .collect();
            chart
                .draw_series(LineSeries::new(
                    lift.iter().map(|p| (p.0, p.2)),
                    colour.stroke_width(2),
                ))
                .map_err(err)?
                .label(named(i, "screening lift"))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            chart
                .draw_series(lift.iter().map(|p| {
                    ErrorBar::new_vertical(p.0, p.1, p.2, p.3, colour.mix(0.35).filled(), 4)
                }))
                .map_err(err)?;
            let tested: Vec<(f64, f64, f64, f64)> = c
                .tests
                .iter()
                .map(|(s, e)| {
                    (
                        *s as f64,
                        100.0 * e.grasp_ci95_low,
                        100.0 * e.grasp_success_rate,
                        100.0 * e.grasp_ci95_high,
                    )
                })
                .collect();
            let dark = darker(colour);
            chart
                .draw_series(tested.iter().map(|p| Circle::new((p.0, p.2), 5, dark.filled())))
                .map_err(err)?
                .label(named(i, "re-test grasp"))
                .legend(move |(x, y)| Circle::new((x + 10, y), 5, dark.filled()));
            chart
                .draw_series(
                    tested.iter().map(|p| {
                        ErrorBar::new_vertical(p.0, p.1, p.2, p.3, dark.stroke_width(2), 10)
                    }),
                )
                .map_err(err)?;
        }
        legend(&mut chart)?;
        Ok(())
    })
}

/// Panels of [`diagnostic_panels`].
pub(super) const DIAGNOSTIC_PANELS: usize = 4;

/// The update's diagnostics against updates, one colour per job: Q on the expert and the
/// agent half (the agent's dashed), the reward Q implies there, the policy's mean log std,
/// and the critic's and actor's gradient norms (the actor's dashed).
fn diagnostic_panels(
    areas: &[DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>],
    jobs: &[Curves],
    x_max: u64,
) -> anyhow::Result<()> {
    type Pick = fn(&pb::UpdateLosses) -> f64;
    type Panel = (&'static str, &'static str, [(&'static str, Option<Pick>); 2]);
    let panels: [Panel; DIAGNOSTIC_PANELS] = [
        (
            "Q(s, a) of the batch's actions",
            "Q",
            [("expert", Some(|l| l.q_expert)), ("agent", Some(|l| l.q_agent))],
        ),
        (
            "implied reward r = Q(s, a) - gamma V(s')",
            "r",
            [("expert", Some(|l| l.reward_expert)), ("agent", Some(|l| l.reward_agent))],
        ),
        ("the policy's mean log std", "log std", [("log std", Some(|l| l.log_std)), ("", None)]),
        (
            "gradient norms",
            "L2 norm",
            [("critic", Some(|l| l.critic_grad_norm)), ("actor", Some(|l| l.actor_grad_norm))],
        ),
    ];
    let one = jobs.len() == 1;
    for (area, (title, y_desc, picks)) in areas.iter().zip(panels) {
        let mut series: Vec<DashedSeries> = Vec::new();
        for (i, c) in jobs.iter().enumerate() {
            for (k, (what, pick)) in picks.iter().enumerate() {
                let Some(pick) = pick else { continue };
                let points = c.losses.iter().map(|(s, l)| (*s as f64, pick(l))).collect();
                let label = if one { (*what).to_owned() } else { format!("{} {what}", c.name) };
                let colour = series_colour(if one { k } else { i });
                series.push((label, colour, points, k == 1));
            }
        }
        dashed_panel(area, title, y_desc, x_max, &series)?;
    }
    Ok(())
}
