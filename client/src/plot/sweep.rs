//! A sweep's figures: success against theta_n (the paper's Figure 4), curves by cell.
use std::path::Path;

use ciql_proto::v1 as pb;
use plotters::prelude::*;

use super::*;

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
