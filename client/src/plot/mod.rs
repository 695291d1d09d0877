//! PNG figures drawn with plotters (bitmap backend, a font compiled in: no Python, no
//! system fonts): the confidence histogram, trajectories coloured by confidence, and the
//! paper's alignment figure (return against trajectory length).
use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;

mod alignment;
mod confidence;
mod curves;
mod sweep;

pub use alignment::{alignment_by_algorithm, return_against_length};
pub use confidence::{confidence_histogram, trajectories_by_confidence};
pub use curves::{Curves, learning_curves};
pub use sweep::{success_against_theta, success_by_cell};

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

/// A labelled line: (label, colour, points).
type Series = (String, RGBColor, Vec<(f64, f64)>);

/// A [`Series`] and whether its line is dashed.
type DashedSeries = (String, RGBColor, Vec<(f64, f64)>, bool);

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

#[cfg(test)]
mod tests {
    use ciql_proto::v1 as pb;

    use super::alignment::fit;
    use super::curves::DIAGNOSTIC_PANELS;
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
