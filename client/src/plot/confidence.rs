//! The confidence figures: the histogram, and the end-effector paths coloured by w.
use std::path::Path;

use ciql_proto::v1 as pb;
use plotters::prelude::*;

use super::*;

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
