//! PNG figures drawn with plotters (bitmap backend, a font compiled in: no Python, no
//! system fonts): the confidence histogram, trajectories coloured by confidence, and the
//! paper's alignment figure (return against trajectory length).
use std::path::Path;
use std::sync::Once;

use ciql_proto::v1 as pb;
use plotters::prelude::*;

const SIZE: (u32, u32) = (1000, 640);

fn fonts() -> anyhow::Result<()> {
    static REGISTER: Once = Once::new();
    let mut result = Ok(());
    REGISTER.call_once(|| {
        result = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        )
        .map_err(|_| anyhow::anyhow!("the compiled-in font does not load"));
    });
    result
}

/// The range of `values` widened on both sides by `pad(max - min)`; `empty` when there are
/// no (finite) values.
fn padded_range(
    values: impl Iterator<Item = f64>,
    pad: impl Fn(f64) -> f64,
    empty: std::ops::Range<f64>,
) -> std::ops::Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return empty;
    }
    let pad = pad(hi - lo);
    (lo - pad)..(hi + pad)
}

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing: {e}")
}

/// The chart's legend, in a white box with a black border.
fn legend<'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, CT>,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)
}

/// `colour` at half its brightness (a series' second kind of mark).
fn darker(colour: RGBColor) -> RGBColor {
    RGBColor(colour.0 / 2, colour.1 / 2, colour.2 / 2)
}

/// Draws into an RGB buffer of `size` with `draw`, then writes it to `path` as a PNG (the
/// `png` crate: plotters' own encoder would pull in a whole image library).
fn render(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    fonts()?;
    let mut pixels = vec![0u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        draw(root.clone())?;
        root.present().map_err(err)?;
    }
    let file = std::fs::File::create(path)
        .map_err(|e| anyhow::anyhow!("creating {}: {e}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), size.0, size.1);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&pixels)?;
    writer.finish()?;
    Ok(())
}

/// The colour of confidence w: red (noise, 0) through yellow to green (1); blue above 1
/// (the actuator stage's weights).
pub fn confidence_colour(w: f64) -> RGBColor {
    if w > 1.0 {
        return RGBColor(40, 90, 220);
    }
    let w = w.clamp(0.0, 1.0);
    let (r, g) =
        if w < 0.5 { (220.0, 40.0 + 360.0 * w) } else { (220.0 - 400.0 * (w - 0.5), 220.0) };
    RGBColor(r as u8, g as u8, 40)
}

pub fn confidence_histogram(path: &Path, h: &pb::Histogram, title: &str) -> anyhow::Result<()> {
    render(path, SIZE, |root| {
        let top = h.counts.iter().copied().max().unwrap_or(1).max(1) as f64 * 1.1;
        let right = h.edges.last().copied().unwrap_or(1.0);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 26))
            .margin(20)
            .x_label_area_size(50)
            .y_label_area_size(80)
            .build_cartesian_2d(0f64..right, 0f64..top)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("confidence w (bins above 1: actuator stage)")
            .y_desc("transitions")
            .disable_x_mesh()
            .draw()
            .map_err(err)?;
        chart
            .draw_series(h.counts.iter().enumerate().map(|(i, &c)| {
                let (lo, hi) = (h.edges[i], h.edges[i + 1]);
                Rectangle::new(
                    [(lo + 0.005, 0.0), (hi - 0.005, c as f64)],
                    confidence_colour((lo + hi) / 2.0).filled(),
                )
            }))
            .map_err(err)?;
        Ok(())
    })
}

/// Each trajectory's end-effector path in two views (top: x-y, side: x-z), every segment
/// coloured by the confidence of its transition.
pub fn trajectories_by_confidence(
    path: &Path,
    trajectories: &[pb::TrajectoryWeights],
    title: &str,
) -> anyhow::Result<()> {
    render(path, (1400, 700), |root| {
        let root = root.titled(title, ("sans-serif", 26)).map_err(err)?;
        let points: Vec<&[f64]> =
            trajectories.iter().flat_map(|t| t.eef_positions.chunks_exact(3)).collect();
        let range = |i: usize| padded_range(points.iter().map(|p| p[i]), |_| 0.02, -1.0..1.0);
        let panels = root.split_evenly((1, 2));
        for (panel, (axis, name)) in
            panels.iter().zip([(1usize, "y (m), top view"), (2, "z (m), side view")])
        {
            let mut chart = ChartBuilder::on(panel)
                .margin(20)
                .x_label_area_size(45)
                .y_label_area_size(70)
                .build_cartesian_2d(range(0), range(axis))
                .map_err(err)?;
            chart.configure_mesh().x_desc("x (m)").y_desc(name).draw().map_err(err)?;
            for t in trajectories {
                let p: Vec<&[f64]> = t.eef_positions.chunks_exact(3).collect();
                chart
                    .draw_series(p.windows(2).zip(&t.weights).map(|(seg, &w)| {
                        PathElement::new(
                            vec![(seg[0][0], seg[0][axis]), (seg[1][0], seg[1][axis])],
                            confidence_colour(w).stroke_width(2),
                        )
                    }))
                    .map_err(err)?;
            }
        }
        Ok(())
    })
}

/// Least-squares line y = a + b x.
fn fit(x: &[f64], y: &[f64]) -> Option<(f64, f64)> {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxx: f64 = x.iter().map(|v| (v - mx).powi(2)).sum();
    if sxx == 0.0 {
        return None;
    }
    let b = x.iter().zip(y).map(|(a, c)| (a - mx) * (c - my)).sum::<f64>() / sxx;
    Some((my - b * mx, b))
}

/// The paper's alignment figure: each trajectory's recovered return against its length.
pub fn return_against_length(
    path: &Path,
    trajectories: &[pb::TrajectoryReturn],
    pearson: Option<f64>,
    title: &str,
) -> anyhow::Result<()> {
    render(path, SIZE, |root| {
        let x: Vec<f64> = trajectories.iter().map(|t| f64::from(t.length)).collect();
        let y: Vec<f64> = trajectories.iter().map(|t| t.discounted_return).collect();
        let span =
            |v: &[f64]| padded_range(v.iter().copied(), |width| (width * 0.08).max(1e-6), 0.0..1.0);
        let r = pearson.map_or("undefined".to_owned(), |p| format!("{p:.3}"));
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("{title}: Pearson r = {r}"), ("sans-serif", 26))
            .margin(20)
            .x_label_area_size(50)
            .y_label_area_size(90)
            .build_cartesian_2d(span(&x), span(&y))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("trajectory length (actions)")
            .y_desc("recovered discounted return")
            .draw()
            .map_err(err)?;
        chart
            .draw_series(x.iter().zip(&y).map(|(&a, &b)| Circle::new((a, b), 5, BLUE.filled())))
            .map_err(err)?;
        if let (Some((a, b)), Some(lo), Some(hi)) =
            (fit(&x, &y), x.iter().copied().reduce(f64::min), x.iter().copied().reduce(f64::max))
        {
            chart
                .draw_series(LineSeries::new(
                    [(lo, a + b * lo), (hi, a + b * hi)],
                    RED.stroke_width(2),
                ))
                .map_err(err)?;
        }
        Ok(())
    })
}

/// A distinct colour per algorithm, in the report's order.
fn series_colour(i: usize) -> RGBColor {
    [
        RGBColor(120, 120, 120),
        RGBColor(230, 140, 20),
        RGBColor(40, 120, 220),
        RGBColor(200, 30, 60),
        RGBColor(40, 160, 80),
    ][i % 5]
}

/// The paper's Figure 4: grasp success (mean ± std over seeds) against theta_n, one line
/// per algorithm.
pub fn success_against_theta(
    path: &Path,
    algorithms: &[String],
    rows: &[pb::TableRow],
    title: &str,
) -> anyhow::Result<()> {
    render(path, SIZE, |root| {
        let thetas: Vec<f64> = rows.iter().filter_map(|r| r.key.parse().ok()).collect();
        let (lo, hi) = thetas
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &t| (a.min(t), b.max(t)));
        let (lo, hi) = if lo.is_finite() { (lo - 5.0, hi + 5.0) } else { (0.0, 180.0) };
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 26))
            .margin(20)
            .x_label_area_size(50)
            .y_label_area_size(70)
            .build_cartesian_2d(lo..hi, 0f64..100f64)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("noise angle theta_n (degrees)")
            .y_desc("grasp success (%)")
            .draw()
            .map_err(err)?;
        for (i, a) in algorithms.iter().enumerate() {
            let colour = series_colour(i);
            let points: Vec<(f64, f64, f64)> = rows
                .iter()
                .filter_map(|r| {
                    Some((r.key.parse::<f64>().ok()?, r.cells.get(i).filter(|c| c.n > 0)?))
                })
                .map(|(t, c)| (t, 100.0 * c.mean, 100.0 * c.std))
                .collect();
            chart
                .draw_series(LineSeries::new(
                    points.iter().map(|&(t, m, _)| (t, m)),
                    colour.stroke_width(2),
                ))
                .map_err(err)?
                .label(a.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            chart
                .draw_series(points.iter().map(|&(t, m, s)| {
                    ErrorBar::new_vertical(
                        t,
                        (m - s).max(0.0),
                        m,
                        (m + s).min(100.0),
                        colour.filled(),
                        8,
                    )
                }))
                .map_err(err)?;
        }
        legend(&mut chart)?;
        Ok(())
    })
}

/// The alignment figure over a sweep: recovered return against length, one colour per
/// algorithm, with each algorithm's mean Pearson r in the legend.
pub fn alignment_by_algorithm(
    path: &Path,
    algorithms: &[String],
    points: &[pb::AlignmentPoint],
    summary: &[pb::AlgorithmSummary],
    title: &str,
) -> anyhow::Result<()> {
    render(path, SIZE, |root| {
        let xs: Vec<f64> = points.iter().map(|p| f64::from(p.length)).collect();
        let ys: Vec<f64> = points.iter().map(|p| p.discounted_return).collect();
        let span =
            |v: &[f64]| padded_range(v.iter().copied(), |width| (width * 0.08).max(1e-6), 0.0..1.0);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 26))
            .margin(20)
            .x_label_area_size(50)
            .y_label_area_size(90)
            .build_cartesian_2d(span(&xs), span(&ys))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("trajectory length (actions)")
            .y_desc("recovered discounted return")
            .draw()
            .map_err(err)?;
        for (i, a) in algorithms.iter().enumerate() {
            let colour = series_colour(i);
            let r = summary
                .iter()
                .find(|s| &s.algorithm == a)
                .and_then(|s| s.pearson_return_length)
                .map_or("undefined".to_owned(), |p| format!("{p:.3}"));
            chart
                .draw_series(points.iter().filter(|p| &p.algorithm == a).map(|p| {
                    Circle::new((f64::from(p.length), p.discounted_return), 4, colour.filled())
                }))
                .map_err(err)?
                .label(format!("{a} (Pearson r {r})"))
                .legend(move |(x, y)| Circle::new((x + 10, y), 4, colour.filled()));
        }
        legend(&mut chart)?;
        Ok(())
    })
}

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

    fn last_step(&self) -> u64 {
        let steps = self.losses.iter().map(|p| p.0);
        steps
            .chain(self.screenings.iter().map(|p| p.0))
            .chain(self.tests.iter().map(|p| p.0))
            .max()
            .unwrap_or(0)
    }
}

/// A labelled line: (label, colour, points).
type Series = (String, RGBColor, Vec<(f64, f64)>);

/// Keeps the last of the points recorded at each step, in step order.
fn newest_per_step<T>(series: &mut Vec<(u64, T)>) {
    series.reverse();
    let mut seen = std::collections::HashSet::new();
    series.retain(|(step, _)| seen.insert(*step));
    series.sort_by_key(|(step, _)| *step);
}

/// One panel of lines against updates.
fn line_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    y_desc: &str,
    x_max: u64,
    series: &[Series],
) -> anyhow::Result<()> {
    let solid: Vec<DashedSeries> = series
        .iter()
        .map(|(label, colour, points)| (label.clone(), *colour, points.clone(), false))
        .collect();
    dashed_panel(area, title, y_desc, x_max, &solid)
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
const DIAGNOSTIC_PANELS: usize = 4;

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

/// A [`Series`] and whether its line is dashed.
type DashedSeries = (String, RGBColor, Vec<(f64, f64)>, bool);

/// [`line_panel`] with some lines dashed (the fourth element).
fn dashed_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    y_desc: &str,
    x_max: u64,
    series: &[DashedSeries],
) -> anyhow::Result<()> {
    let y = padded_range(
        series.iter().flat_map(|s| s.2.iter().map(|p| p.1)),
        |d| 0.05 * d.max(1e-6),
        0.0..1.0,
    );
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..(x_max.max(1) as f64), y)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("updates")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_desc(y_desc)
        .draw()
        .map_err(err)?;
    for (label, colour, points, dashed) in series {
        let style = colour.stroke_width(2);
        let drawn = if *dashed {
            chart.draw_series(DashedLineSeries::new(points.iter().copied(), 6, 4, style))
        } else {
            chart.draw_series(LineSeries::new(points.iter().copied(), style))
        };
        let colour = *colour;
        drawn.map_err(err)?.label(label.as_str()).legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
        });
    }
    legend(&mut chart)?;
    Ok(())
}

/// One panel per job of a sweep (its cell and seed in the panel's title): screening lift
/// and re-test grasp success against updates, with 95% Wilson intervals, on shared axes.
pub fn success_by_cell(path: &Path, cells: &[Curves], title: &str) -> anyhow::Result<()> {
    let columns = (cells.len() as f64).sqrt().ceil().max(1.0) as usize;
    let rows = cells.len().div_ceil(columns).max(1);
    render(path, (420 * columns as u32, 300 * rows as u32 + 50), |root| {
        let (top, body) = root.split_vertically(50);
        top.titled(title, ("sans-serif", 26)).map_err(err)?;
        let x_max = cells.iter().map(Curves::last_step).max().unwrap_or(1).max(1) as f64;
        for (c, area) in cells.iter().zip(body.split_evenly((rows, columns))) {
            let mut chart = ChartBuilder::on(&area)
                .caption(&c.name, ("sans-serif", 16))
                .margin(8)
                .x_label_area_size(28)
                .y_label_area_size(40)
                .build_cartesian_2d(0f64..x_max, 0f64..100f64)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_labels(4)
                .y_labels(5)
                .x_label_formatter(&|x| format!("{x:.0}"))
                .draw()
                .map_err(err)?;
            let colour = series_colour(0);
            let lift = c.screenings.iter().map(|(s, e)| (*s as f64, 100.0 * e.lift_success_rate));
            chart.draw_series(LineSeries::new(lift, colour.stroke_width(1))).map_err(err)?;
            let dark = darker(colour);
            chart
                .draw_series(c.tests.iter().map(|(s, e)| {
                    let (x, m) = (*s as f64, 100.0 * e.grasp_success_rate);
                    let (lo, hi) = (100.0 * e.grasp_ci95_low, 100.0 * e.grasp_ci95_high);
                    ErrorBar::new_vertical(x, lo, m, hi, dark.stroke_width(2), 8)
                }))
                .map_err(err)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_size(path: &Path) -> (u32, u32) {
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{} is a PNG", path.display());
        (
            u32::from_be_bytes(bytes[16..20].try_into().unwrap()),
            u32::from_be_bytes(bytes[20..24].try_into().unwrap()),
        )
    }

    #[test]
    fn the_three_figures_are_written_as_pngs() {
        let dir = tempfile::tempdir().unwrap();
        let h = pb::Histogram {
            edges: (0..=10).map(|i| f64::from(i) / 10.0).chain([2.0]).collect(),
            counts: vec![5, 1, 2, 3, 4, 5, 6, 7, 8, 9, 3],
        };
        confidence_histogram(&dir.path().join("h.png"), &h, "histogram").unwrap();
        assert_eq!(png_size(&dir.path().join("h.png")), SIZE);
        let t = pb::TrajectoryWeights {
            index: 0,
            name: "demo_1".into(),
            weights: vec![0.0, 0.5, 1.0, 1.5],
            eef_positions: (0..15).map(|i| f64::from(i) * 0.01).collect(),
        };
        trajectories_by_confidence(&dir.path().join("t.png"), &[t], "paths").unwrap();
        assert_eq!(png_size(&dir.path().join("t.png")), (1400, 700));
        let r: Vec<pb::TrajectoryReturn> = (0..5)
            .map(|i| pb::TrajectoryReturn {
                index: i,
                name: format!("demo_{i}"),
                length: 100 + 20 * i,
                discounted_return: 10.0 - f64::from(i),
            })
            .collect();
        return_against_length(&dir.path().join("r.png"), &r, Some(-1.0), "alignment").unwrap();
        assert_eq!(png_size(&dir.path().join("r.png")), SIZE);
        let algorithms = vec!["iq-learn".to_owned(), "ciql-a".to_owned()];
        let stat = |m: f64| pb::Stat { mean: m, std: 0.1, n: 3, ..Default::default() };
        let rows: Vec<pb::TableRow> = [30.0, 60.0, 90.0]
            .iter()
            .map(|&t| pb::TableRow { key: format!("{t}"), cells: vec![stat(0.2), stat(t / 100.0)] })
            .collect();
        success_against_theta(&dir.path().join("f4.png"), &algorithms, &rows, "figure 4").unwrap();
        assert_eq!(png_size(&dir.path().join("f4.png")), SIZE);
        let points: Vec<pb::AlignmentPoint> = (0..6)
            .map(|i| pb::AlignmentPoint {
                algorithm: algorithms[i % 2].clone(),
                length: 100 + 10 * i as u32,
                discounted_return: i as f64,
            })
            .collect();
        alignment_by_algorithm(&dir.path().join("a.png"), &algorithms, &points, &[], "alignment")
            .unwrap();
        assert_eq!(png_size(&dir.path().join("a.png")), SIZE);
    }

    fn events() -> Vec<pb::JobEvent> {
        use pb::job_event::Body;
        let e = |r: f64| pb::Evaluation {
            episodes: 10,
            grasp_success_rate: r,
            lift_success_rate: r,
            grasp_ci95_low: r * 0.5,
            grasp_ci95_high: (r * 1.5).min(1.0),
            lift_ci95_low: r * 0.5,
            lift_ci95_high: (r * 1.5).min(1.0),
            ..Default::default()
        };
        let mut events = Vec::new();
        for step in (100..=1000).step_by(100) {
            let losses = pb::UpdateLosses {
                critic_loss: 1.0 / step as f64,
                actor_loss: -0.1,
                ..Default::default()
            };
            events.push(pb::JobEvent {
                body: Some(Body::Progress(pb::JobProgress {
                    step,
                    losses: Some(losses),
                    ..Default::default()
                })),
                ..Default::default()
            });
            if step % 500 == 0 {
                let evaluation = Some(e(step as f64 / 2000.0));
                events.push(pb::JobEvent {
                    body: Some(Body::Screened(pb::JobScreened { step, evaluation, kept: true })),
                    ..Default::default()
                });
            }
        }
        // Resumed from 800: its progress repeats and the newest counts.
        let again = pb::UpdateLosses { critic_loss: 7.0, ..Default::default() };
        events.push(pb::JobEvent {
            body: Some(Body::Progress(pb::JobProgress {
                step: 900,
                losses: Some(again),
                ..Default::default()
            })),
            ..Default::default()
        });
        events.push(pb::JobEvent {
            body: Some(Body::Tested(pb::JobTested {
                step: 500,
                evaluation: Some(e(0.3)),
                ..Default::default()
            })),
            ..Default::default()
        });
        events
    }

    #[test]
    fn learning_curves_of_one_job_and_of_several() {
        let c = Curves::from_events("job-1", &events());
        assert_eq!(c.losses.len(), 10);
        assert_eq!(c.losses[8], (900, pb::UpdateLosses { critic_loss: 7.0, ..Default::default() }));
        assert_eq!((c.screenings.len(), c.tests.len(), c.last_step()), (2, 1, 1000));
        let dir = tempfile::tempdir().unwrap();
        learning_curves(&dir.path().join("one.png"), std::slice::from_ref(&c), "job 1").unwrap();
        assert_eq!(
            png_size(&dir.path().join("one.png")),
            (1200, (3 + DIAGNOSTIC_PANELS as u32) * 360 + 50)
        );
        let other = Curves { name: "job-2".into(), ..c.clone() };
        learning_curves(&dir.path().join("two.png"), &[c.clone(), other.clone()], "jobs").unwrap();
        assert_eq!(
            png_size(&dir.path().join("two.png")),
            (1200, (3 + DIAGNOSTIC_PANELS as u32) * 360 + 50)
        );
        // Five cells: a grid of 3 x 2 panels.
        let cells = vec![c.clone(), other, c.clone(), c.clone(), Curves::default()];
        success_by_cell(&dir.path().join("cells.png"), &cells, "sweep").unwrap();
        assert_eq!(png_size(&dir.path().join("cells.png")), (3 * 420, 2 * 300 + 50));
    }

    #[test]
    fn colours_run_from_red_noise_to_green_and_blue_actuation() {
        assert_eq!(confidence_colour(0.0), RGBColor(220, 40, 40));
        assert_eq!(confidence_colour(1.0), RGBColor(20, 220, 40));
        assert_eq!(confidence_colour(1.5), RGBColor(40, 90, 220));
        assert_eq!(fit(&[0.0, 1.0, 2.0], &[1.0, 3.0, 5.0]), Some((1.0, 2.0)));
    }
}
