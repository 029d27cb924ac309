//! SVG heatmaps of distance matrices: one cell per pair, subject labels on
//! both axes, the value printed in each cell (up to 12 subjects) and a
//! colour bar with its scale.

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;

use super::CompareError;

/// Viridis, sampled at 0, 1/4, 1/2, 3/4, 1 and interpolated linearly.
fn colour(t: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * 4.0;
    let i = (x.floor() as usize).min(3);
    let f = x - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    let mix = |p: f64, q: f64| (p + f * (q - p)).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Writes `matrix` (rows and columns in `labels` order) as an SVG heatmap,
/// colours scaled to [0, max(1e-12, largest entry)].
pub fn write_heatmap(
    path: &Path,
    title: &str,
    labels: &[String],
    matrix: &[Vec<f64>],
) -> Result<(), CompareError> {
    let fail = |e: &dyn std::fmt::Display| CompareError::Output {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let n = labels.len();
    let cell: i32 = if n <= 8 { 60 } else { (480 / n as i32).max(12) };
    let label_w: i32 = 14
        + 8 * labels
            .iter()
            .map(|l| l.chars().count())
            .max()
            .unwrap_or(1)
            .min(24) as i32;
    let (x0, y0) = (label_w + 10, 70);
    let grid = cell * n as i32;
    // Wide enough for the title too (~8 px per character at 18 px).
    let width = (x0 + grid + 120).max(20 + 8 * title.chars().count() as i32);
    let height = y0 + grid + 40;
    let max = matrix
        .iter()
        .flatten()
        .fold(0.0f64, |m, &v| if v.is_finite() { m.max(v) } else { m });
    let scale = max.max(1e-12);
    let root = SVGBackend::new(path, (width as u32, height as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let font = |size: i32| ("sans-serif", size).into_font();
    let short = |l: &str| l.chars().take(24).collect::<String>();
    root.draw(&Text::new(title.to_string(), (10, 10), font(18)))
        .map_err(|e| fail(&e))?;
    for (i, row) in matrix.iter().enumerate() {
        let y = y0 + cell * i as i32;
        let style = font(13)
            .into_text_style(&root)
            .pos(Pos::new(HPos::Right, VPos::Center));
        root.draw(&Text::new(short(&labels[i]), (x0 - 6, y + cell / 2), style))
            .map_err(|e| fail(&e))?;
        for (j, &v) in row.iter().enumerate() {
            let x = x0 + cell * j as i32;
            let c = colour(v / scale);
            root.draw(&Rectangle::new([(x, y), (x + cell, y + cell)], c.filled()))
                .map_err(|e| fail(&e))?;
            if n <= 12 {
                let light = (c.0 as u32 + c.1 as u32 + c.2 as u32) < 380;
                let ink = if light { WHITE } else { BLACK };
                let style = font(11)
                    .into_text_style(&root)
                    .color(&ink)
                    .pos(Pos::new(HPos::Center, VPos::Center));
                root.draw(&Text::new(
                    format!("{v:.2}"),
                    (x + cell / 2, y + cell / 2),
                    style,
                ))
                .map_err(|e| fail(&e))?;
            }
        }
    }
    for (j, l) in labels.iter().enumerate() {
        let x = x0 + cell * j as i32 + cell / 2;
        let style = font(13)
            .into_text_style(&root)
            .pos(Pos::new(HPos::Center, VPos::Bottom));
        root.draw(&Text::new(short(l), (x, y0 - 6), style))
            .map_err(|e| fail(&e))?;
    }
    // Colour bar: 100 bands from 0 (bottom) to the largest value (top).
    let (bx, bw) = (x0 + grid + 20, 18);
    for b in 0..100 {
        let (top, bottom) = (y0 + grid * b / 100, y0 + grid * (b + 1) / 100);
        let c = colour(1.0 - (b as f64 + 0.5) / 100.0);
        root.draw(&Rectangle::new(
            [(bx, top), (bx + bw, bottom.max(top + 1))],
            c.filled(),
        ))
        .map_err(|e| fail(&e))?;
    }
    root.draw(&Rectangle::new(
        [(bx, y0), (bx + bw, y0 + grid)],
        BLACK.stroke_width(1),
    ))
    .map_err(|e| fail(&e))?;
    for t in 0..=4 {
        let y = y0 + grid - grid * t / 4;
        let style = font(11)
            .into_text_style(&root)
            .pos(Pos::new(HPos::Left, VPos::Center));
        root.draw(&Text::new(
            format!("{:.3}", scale * t as f64 / 4.0),
            (bx + bw + 4, y),
            style,
        ))
        .map_err(|e| fail(&e))?;
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heatmap_has_labels_cells_and_colour_bar() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.svg");
        let labels = vec!["alpha".to_string(), "beta".to_string()];
        write_heatmap(
            &path,
            "depth geodesic",
            &labels,
            &[vec![0.0, 0.25], vec![0.25, 0.0]],
        )
        .unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        for needle in ["alpha", "beta", "depth geodesic", "0.25", "0.250"] {
            assert!(svg.contains(needle), "{needle} missing");
        }
        // 4 cells + 100 colour-bar bands (+ the background and the bar frame).
        assert!(svg.matches("<rect").count() >= 104);
        assert_eq!(colour(0.0), RGBColor(68, 1, 84));
        assert_eq!(colour(1.0), RGBColor(253, 231, 37));
    }
}
