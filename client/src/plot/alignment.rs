//! The alignment figures: recovered return against trajectory length, by algorithm.
use std::path::Path;

use ciql_proto::v1 as pb;
use plotters::prelude::*;

use super::*;

/// Least-squares line y = a + b x.
pub(super) fn fit(x: &[f64], y: &[f64]) -> Option<(f64, f64)> {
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
