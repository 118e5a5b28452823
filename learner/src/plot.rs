//! SVG plots of runs: step responses, learning curves, comparison curves (plotters, SVG backend:
//! no system fonts needed).

use crate::error::{invalid, Result};
use gyro_sim::Trajectory;
use plotters::prelude::*;

fn range_of<'a>(series: impl IntoIterator<Item = &'a [f64]>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in series {
        for &v in s {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if !lo.is_finite() || !hi.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

/// Step response: angles and references [deg] over time on top, voltages [V] below.
pub fn step_response(path: &std::path::Path, traj: &Trajectory, title: &str) -> Result<()> {
    let root = SVGBackend::new(path, (900, 700)).into_drawing_area();
    root.fill(&WHITE)
        .map_err(|e| invalid(format!("plot: {e}")))?;
    let root = root
        .titled(title, ("sans-serif", 20))
        .map_err(|e| invalid(format!("plot: {e}")))?;
    let (top, bottom) = root.split_vertically(420);
    let deg = |v: &[f64]| v.iter().map(|x| x.to_degrees()).collect::<Vec<_>>();
    let (theta, phi, theta_ref, phi_ref) = (
        deg(&traj.theta),
        deg(&traj.phi),
        deg(&traj.theta_ref),
        deg(&traj.phi_ref),
    );
    let t_end = traj.t.last().copied().unwrap_or(1.0);
    let err = |e: DrawingAreaErrorKind<_>| invalid(format!("plot: {e}"));
    let mut chart = ChartBuilder::on(&top)
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..t_end, {
            let (lo, hi) = range_of([&theta[..], &phi[..], &theta_ref[..], &phi_ref[..]]);
            lo..hi
        })
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc("angle [deg]")
        .draw()
        .map_err(err)?;
    let series: [(&[f64], RGBColor, &str, bool); 4] = [
        (&theta, BLUE, "θ", false),
        (&theta_ref, BLUE, "θ_ref", true),
        (&phi, RED, "φ", false),
        (&phi_ref, RED, "φ_ref", true),
    ];
    for (values, color, label, dashed) in series {
        let points = traj.t.iter().copied().zip(values.iter().copied());
        let style = if dashed {
            color.mix(0.5).stroke_width(1)
        } else {
            color.stroke_width(2)
        };
        chart
            .draw_series(LineSeries::new(points, style))
            .map_err(err)?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    let mut chart = ChartBuilder::on(&bottom)
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..t_end, {
            let (lo, hi) = range_of([&traj.u_theta[..], &traj.u_phi[..]]);
            lo..hi
        })
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc("voltage [V]")
        .draw()
        .map_err(err)?;
    for (values, color, label) in [(&traj.u_theta, BLUE, "u_θ"), (&traj.u_phi, RED, "u_φ")] {
        let points = traj.t.iter().copied().zip(values.iter().copied());
        chart
            .draw_series(LineSeries::new(points, color.stroke_width(2)))
            .map_err(err)?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(|e| invalid(format!("plot: {e}")))?;
    Ok(())
}

/// A learning curve: success rate against updates.
pub fn learning_curve(path: &std::path::Path, points: &[(f64, f64)], title: &str) -> Result<()> {
    let root = SVGBackend::new(path, (800, 450)).into_drawing_area();
    root.fill(&WHITE)
        .map_err(|e| invalid(format!("plot: {e}")))?;
    let x_end = points.iter().map(|p| p.0).fold(1.0, f64::max);
    let err = |e: DrawingAreaErrorKind<_>| invalid(format!("plot: {e}"));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..x_end, 0.0..1.0)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("updates")
        .y_desc("success rate")
        .x_label_formatter(&|x| si(*x))
        .draw()
        .map_err(err)?;
    chart
        .draw_series(LineSeries::new(
            points.iter().copied(),
            BLUE.stroke_width(2),
        ))
        .map_err(err)?;
    chart
        .draw_series(points.iter().map(|p| Circle::new(*p, 3, BLUE.filled())))
        .map_err(err)?;
    root.present().map_err(|e| invalid(format!("plot: {e}")))?;
    Ok(())
}

/// Several named series on one chart (learning curves, KL tracking): [`bands`] without spread.
pub fn curves(
    path: &std::path::Path,
    series: &[(String, Vec<(f64, f64)>)],
    title: &str,
    x_desc: &str,
    y_range: std::ops::Range<f64>,
) -> Result<()> {
    let lines: Vec<crate::compare::Band> = series
        .iter()
        .map(|(label, points)| crate::compare::Band {
            label: label.clone(),
            points: points
                .iter()
                .map(|&(x, y)| crate::compare::BandPoint {
                    x,
                    mean: y,
                    std: 0.0,
                    n: 1,
                })
                .collect(),
        })
        .collect();
    bands(path, &lines, title, x_desc, y_range)
}

/// Mean ± std bands of several methods on one chart: the mean as a line, mean ± std shaded.
pub fn bands(
    path: &std::path::Path,
    bands: &[crate::compare::Band],
    title: &str,
    x_desc: &str,
    y_range: std::ops::Range<f64>,
) -> Result<()> {
    let root = SVGBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE)
        .map_err(|e| invalid(format!("plot: {e}")))?;
    let x_end = bands
        .iter()
        .flat_map(|b| b.points.iter().map(|p| p.x))
        .fold(1.0, f64::max);
    let err = |e: DrawingAreaErrorKind<_>| invalid(format!("plot: {e}"));
    let (lo, hi) = (y_range.start, y_range.end);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..x_end, y_range)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .x_label_formatter(&|x| si(*x))
        .draw()
        .map_err(err)?;
    for (i, band) in bands.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        if band.points.len() > 1 && band.points.iter().any(|p| p.std > 0.0) {
            let upper = band.points.iter().map(|p| (p.x, (p.mean + p.std).min(hi)));
            let lower = band
                .points
                .iter()
                .rev()
                .map(|p| (p.x, (p.mean - p.std).max(lo)));
            chart
                .draw_series(std::iter::once(Polygon::new(
                    upper.chain(lower).collect::<Vec<_>>(),
                    color.mix(0.18).filled(),
                )))
                .map_err(err)?;
        }
        chart
            .draw_series(LineSeries::new(
                band.points.iter().map(|p| (p.x, p.mean)),
                color.stroke_width(2),
            ))
            .map_err(err)?
            .label(band.label.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(|e| invalid(format!("plot: {e}")))?;
    Ok(())
}

/// A count as people read it on an axis: 950, 10k, 1.2M.
pub fn si(x: f64) -> String {
    let a = x.abs();
    let (v, unit) = if a >= 1e9 {
        (x / 1e9, "G")
    } else if a >= 1e6 {
        (x / 1e6, "M")
    } else if a >= 1e3 {
        (x / 1e3, "k")
    } else {
        (x, "")
    };
    let text = format!("{v:.1}");
    let text = text.strip_suffix(".0").unwrap_or(&text);
    format!("{text}{unit}")
}

#[cfg(test)]
mod tests {
    #[test]
    fn axis_counts_read_like_people_write_them() {
        for (x, s) in [
            (0.0, "0"),
            (950.0, "950"),
            (10_000.0, "10k"),
            (1_200_000.0, "1.2M"),
            (12_500.0, "12.5k"),
            (2.5, "2.5"),
        ] {
            assert_eq!(super::si(x), s);
        }
    }
}
