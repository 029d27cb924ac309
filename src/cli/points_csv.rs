//! The points CSV of `track --target-points` and `feature --points`: columns
//! read by name from the header (any order, case-insensitive, quoted or not,
//! extra columns such as a pandas or R index ignored), so that a file written
//! `z,y,x` is not read as x,y,z.

use crate::Vec3;
use anyhow::{bail, Context};
use std::path::Path;

/// Name of the optional per-point area column (mm^2).
pub const AREA_COLUMN: &str = "area_mm2";

/// Whether a file without a header line is accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Header {
    /// The first line must name the columns.
    Required,
    /// Without a header the columns are `x,y,z[,area_mm2]` in that order.
    Optional,
}

/// Points read from a CSV, with the area column when the file has one.
#[derive(Debug, Clone)]
pub struct PointsCsv {
    /// World positions, mm.
    pub points: Vec<Vec3>,
    /// Area each point represents, mm^2 (column `area_mm2`).
    pub areas: Option<Vec<f64>>,
    /// The file's line number (1-based) of each point, for messages.
    pub lines: Vec<usize>,
}

/// Splits a line at the file's delimiter, fields trimmed and unquoted.
fn fields(line: &str, delim: Option<char>) -> Vec<&str> {
    fn unquote(f: &str) -> &str {
        let f = f.trim();
        f.strip_prefix('"')
            .and_then(|f| f.strip_suffix('"'))
            .unwrap_or(f)
            .trim()
    }
    match delim {
        Some(d) => line.split(d).map(unquote).collect(),
        None => line.split_whitespace().map(unquote).collect(),
    }
}

/// Reads a points CSV (`#` lines and blank lines skipped). A header names
/// the columns x, y, z and optionally `area_mm2`, in any order; other
/// columns are ignored. The delimiter is the first of `,` `;` found in the
/// first line, else white space (spaces and tabs alike).
pub fn read_points_csv(path: &Path, header: Header) -> anyhow::Result<PointsCsv> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text); // spreadsheet BOM
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
        .peekable();
    let Some(&(_, first)) = lines.peek() else {
        bail!("{}: no points (the file is empty)", path.display());
    };
    // Tab is white space, not a delimiter of its own: hand-typed and
    // exported files mix `x y<TAB>z`, and a tab is never inside a number.
    let delim = [',', ';'].into_iter().find(|&d| first.contains(d));
    let first_fields = fields(first, delim);
    let numeric = first_fields.iter().all(|f| f.parse::<f64>().is_ok());
    // Column index of x, y, z and of the area.
    let (cols, area_col, ncols) = if numeric {
        if header == Header::Required {
            bail!(
                "{}: the first line must be a header naming the columns x,y,z (got {first:?})",
                path.display()
            );
        }
        match first_fields.len() {
            3 => ([0, 1, 2], None, 3),
            4 => ([0, 1, 2], Some(3), 4),
            n => bail!(
                "{}: without a header the lines must be x,y,z or x,y,z,{AREA_COLUMN}; the first \
                 has {n} fields",
                path.display()
            ),
        }
    } else {
        lines.next();
        let names: Vec<String> = first_fields.iter().map(|f| f.to_lowercase()).collect();
        let find = |want: &str| -> anyhow::Result<Option<usize>> {
            let mut at = names.iter().enumerate().filter(|(_, n)| *n == want);
            match (at.next(), at.next()) {
                (Some((i, _)), None) => Ok(Some(i)),
                (None, _) => Ok(None),
                (Some(_), Some(_)) => bail!(
                    "{}: the header {first:?} names column {want} twice",
                    path.display()
                ),
            }
        };
        let [x, y, z] = [find("x")?, find("y")?, find("z")?];
        let missing: Vec<&str> = [(x, "x"), (y, "y"), (z, "z")]
            .iter()
            .filter(|(c, _)| c.is_none())
            .map(|(_, n)| *n)
            .collect();
        let (Some(x), Some(y), Some(z)) = (x, y, z) else {
            bail!(
                "{}: the header {first:?} has no column {}: expected a header x,y,z (columns \
                 are read by name, in any order; optionally {AREA_COLUMN}; others ignored)",
                path.display(),
                missing.join(", ")
            );
        };
        let area = find(AREA_COLUMN)?;
        let ignored: Vec<&str> = first_fields
            .iter()
            .enumerate()
            .filter(|(i, _)| ![Some(x), Some(y), Some(z), area].contains(&Some(*i)))
            .map(|(_, f)| *f)
            .collect();
        if !ignored.is_empty() {
            tracing::info!("{}: ignoring columns {ignored:?}", path.display());
        }
        ([x, y, z], area, names.len())
    };
    let (mut points, mut areas, mut numbers) = (Vec::new(), Vec::new(), Vec::new());
    for (n, line) in lines {
        let f = fields(line, delim);
        if f.len() != ncols {
            bail!(
                "{} line {n}: {} fields where the first line has {ncols}",
                path.display(),
                f.len()
            );
        }
        let num = |c: usize, name: &str| -> anyhow::Result<f64> {
            f[c].parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .with_context(|| {
                    format!(
                        "{} line {n}: column {name}: {:?} is not a finite number",
                        path.display(),
                        f[c]
                    )
                })
        };
        points.push(Vec3::new(
            num(cols[0], "x")?,
            num(cols[1], "y")?,
            num(cols[2], "z")?,
        ));
        if let Some(c) = area_col {
            areas.push(num(c, AREA_COLUMN)?);
        }
        numbers.push(n);
    }
    if points.is_empty() {
        bail!("{}: no points (only a header)", path.display());
    }
    Ok(PointsCsv {
        points,
        areas: area_col.map(|_| areas),
        lines: numbers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(text: &str, header: Header) -> anyhow::Result<PointsCsv> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("p.csv");
        std::fs::write(&path, text)?;
        read_points_csv(&path, header)
    }

    /// Columns by name in any order, quoted (R), with an index column
    /// (pandas) and CRLF line ends: the same point every time.
    #[test]
    fn columns_are_read_by_name() {
        let want = Vec3::new(1.0, 2.0, 3.0);
        for text in [
            "x,y,z\n1,2,3\n",
            "z,y,x\n3,2,1\n",
            "\"x\",\"y\",\"z\"\r\n1,2,3\r\n",
            "\"\",\"X\",\"Y\",\"Z\"\n\"1\",1,2,3\n",
            ",x,y,z\n0,1,2,3\n",
            "id,z,x,y,label\n7,3,1,2,wall\n",
            "x, y, z\n1.0e0, 2, 3\n",
            "x;y;z\n1;2;3\n",
        ] {
            let p = read(text, Header::Required).unwrap();
            assert_eq!(p.points, vec![want], "{text:?}");
            assert!(p.areas.is_none());
        }
        let p = read("area_mm2,z,y,x\n0.5,3,2,1\n", Header::Required).unwrap();
        assert_eq!((p.points[0], p.areas), (want, Some(vec![0.5])));
    }

    /// Without a header: positional x,y,z[,area] only where allowed.
    #[test]
    fn headerless_files_are_positional_where_allowed() {
        let p = read("1 2 3 0.5\n4 5 6 0.25\n", Header::Optional).unwrap();
        assert_eq!(p.points[1], Vec3::new(4.0, 5.0, 6.0));
        assert_eq!(p.areas, Some(vec![0.5, 0.25]));
        // Tabs and spaces mixed (and runs of them) are one white-space
        // delimiter, with or without a header.
        let p = read("-1 -3.5\t-12.5\n2\t\t4  6\n", Header::Optional).unwrap();
        assert_eq!(
            p.points,
            vec![Vec3::new(-1.0, -3.5, -12.5), Vec3::new(2.0, 4.0, 6.0)]
        );
        assert_eq!(p.lines, vec![1, 2]);
        let p = read("z\tx y\n3 1\t2\n", Header::Required).unwrap();
        assert_eq!(p.points, vec![Vec3::new(1.0, 2.0, 3.0)]);
        let e = format!(
            "{:#}",
            read("1 2\t3\n4\t5\n", Header::Optional).unwrap_err()
        );
        assert!(
            e.contains("line 2: 2 fields where the first line has 3"),
            "{e}"
        );
        let e = read("1,2,3\n", Header::Required).unwrap_err().to_string();
        assert!(e.contains("header naming the columns x,y,z"), "{e}");
    }

    /// Bad files: each message names the problem.
    #[test]
    fn bad_files_say_what_is_wrong() {
        for (text, msg) in [
            ("a,b,c\n1,2,3\n", "no column x, y, z"),
            ("x,y,q\n1,2,3\n", "no column z"),
            ("x,y,z,x\n1,2,3,4\n", "column x twice"),
            ("x,y,z\n", "no points (only a header)"),
            ("", "no points (the file is empty)"),
            ("x,y,z\n1,2\n", "2 fields where the first line has 3"),
            (
                "x,y,z\n1,nan,3\n",
                "column y: \"nan\" is not a finite number",
            ),
        ] {
            let e = format!("{:#}", read(text, Header::Optional).unwrap_err());
            assert!(e.contains(msg), "{text:?}: {e}");
        }
    }
}
