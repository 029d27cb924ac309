//! Mask cleanup (threshold, largest 6-connected component, enclosed holes
//! filled) and erosion with the 6-connected cross (METHOD.md §0, §3 step 1).

use super::{read_image, Grid, Image, Mask, Volume, VolumeError};
use ndarray::Array3;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How a NIfTI image becomes a binary organ mask.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MaskConfig {
    /// Keep only voxels equal to this label (after scl_slope/inter); `None`:
    /// threshold at > 0.5 for float images and scaled integer images (a
    /// slope other than 0 or 1, or an intercept), != 0 for integer images.
    pub label: Option<i64>,
    /// Keep only the largest 6-connected component (default true).
    pub keep_largest: bool,
    /// Fill background cavities not connected to the image border (default true).
    pub fill_holes: bool,
    /// Largest fraction of the image's border voxels the cleaned mask may
    /// cover (default 0.5; 1 disables the check). An organ cropped tightly
    /// touches the border in patches; an inverted mask (organ = 0) or an
    /// image of ones covers all of it, and would be meshed as the field of
    /// view's box.
    pub max_border_fraction: f64,
}

/// Largest `mask.label`: voxel values are compared as f64, which holds every
/// integer exactly up to 2^53.
pub const MAX_LABEL: i64 = 1 << 53;

impl MaskConfig {
    /// Checks the label and the border fraction (keys without the `mask.` prefix).
    pub fn validate(&self) -> Result<(), crate::bounds::BadValue> {
        match self.label {
            // Label 0 is the background of a label image: selecting it would
            // make the organ everything but the organs.
            Some(l) if !(1..=MAX_LABEL).contains(&l) => Err(crate::bounds::BadValue::new(
                "label",
                l.to_string(),
                format!("in 1..={MAX_LABEL} (a positive organ label; 0 is the background)"),
            )),
            _ => Ok(()),
        }?;
        // 0 would refuse every organ that touches the border at all (a
        // cut field of view is only noted).
        crate::bounds::number(
            "max_border_fraction",
            self.max_border_fraction,
            std::ops::Bound::Excluded(0.0),
            std::ops::Bound::Included(1.0),
            "fraction of the image border's voxels; 1 disables the check",
        )
    }
}

impl Default for MaskConfig {
    fn default() -> Self {
        MaskConfig {
            label: None,
            keep_largest: true,
            fill_holes: true,
            max_border_fraction: 0.5,
        }
    }
}

/// Reads a NIfTI file and cleans it into a mask ([`read_image`] + [`clean_mask`]);
/// errors name the file.
pub fn read_mask(path: &Path, cfg: &MaskConfig) -> Result<Mask, VolumeError> {
    let image = read_image(path)?;
    clean_mask_named(&image, cfg, &path.display().to_string())
}

/// Thresholds an image into a 0/1 mask, keeps its largest 6-connected
/// component and fills enclosed holes. Errors on NaN/infinite voxels, on an
/// empty result and on one covering over `cfg.max_border_fraction` of the
/// image border (inverted, or not a segmentation).
pub fn clean_mask(image: &Image, cfg: &MaskConfig) -> Result<Mask, VolumeError> {
    clean_mask_named(image, cfg, "mask")
}

/// [`clean_mask`] with errors naming the image `name` (its file).
pub fn clean_mask_named(image: &Image, cfg: &MaskConfig, name: &str) -> Result<Mask, VolumeError> {
    let vol = &image.volume;
    // Count in memory order (fast); locate the first bad voxel only if any.
    let bad = match vol.data.as_slice_memory_order() {
        Some(sl) => sl.iter().filter(|v| !v.is_finite()).count(),
        None => vol.data.iter().filter(|v| !v.is_finite()).count(),
    };
    if bad > 0 {
        let first = vol
            .data
            .indexed_iter()
            .find(|(_, v)| !v.is_finite())
            .map(|((i, j, k), _)| [i, j, k])
            .unwrap_or_default();
        return Err(VolumeError::NonFinite {
            source_name: name.to_string(),
            count: bad,
            first,
        });
    }
    // Scaled integers are real values, as a float image's are (nibabel's
    // get_fdata): a 0-255 probability map with slope 1/255 is thresholded at
    // 0.5, not at != 0 (every voxel above 1/255 had been the organ).
    let float = image.voxel_type.is_float() || image.scaled;
    let on = |v: f64| -> u8 {
        let on = match cfg.label {
            Some(l) => v.round() == l as f64 && (v - v.round()).abs() < 1e-6,
            None if float => v > 0.5,
            None => v != 0.0,
        };
        on as u8
    };
    // Threshold in memory order (NIfTI data are x-fastest), then reorder the
    // u8 result to C order: flat index = (i * ny + j) * nz + k.
    let bits = vol.data.map(|&v| on(v));
    let m: Vec<u8> = if bits.is_standard_layout() {
        bits.into_raw_vec_and_offset().0
    } else {
        bits.as_standard_layout().iter().copied().collect()
    };
    clean_flat(vol.grid.clone(), m, cfg, name)
}

/// Cleanup of a mask that is already binary (in-memory frames: simulator,
/// demo, MRD): any non-zero voxel is set, then the same largest-component and
/// hole filling as [`clean_mask`].
pub fn clean_binary_mask(mask: Mask, cfg: &MaskConfig) -> Result<Mask, VolumeError> {
    let m: Vec<u8> = mask.data.iter().map(|&v| (v != 0) as u8).collect();
    clean_flat(mask.grid, m, cfg, "mask")
}

/// Largest component and hole filling on a 0/1 mask flattened in C order.
fn clean_flat(
    grid: Grid,
    mut m: Vec<u8>,
    cfg: &MaskConfig,
    name: &str,
) -> Result<Mask, VolumeError> {
    let dims = grid.dims;
    // In-memory masks too (the simulator's, demo's): one check for both paths.
    if dims.iter().any(|&d| d < 3) {
        return Err(VolumeError::TwoDimensional {
            source_name: name.to_string(),
            dims,
        });
    }
    if !m.contains(&1) {
        return Err(VolumeError::EmptyMask(name.to_string()));
    }
    if cfg.keep_largest || cfg.fill_holes {
        // Work on the foreground's bounding box grown by one voxel (clipped to
        // the image): everything outside it is background connected to the
        // border, so the result is the same at a fraction of the cost.
        let (lo, hi) = bounding_box(&m, dims);
        let sub_dims = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
        let mut sub = copy_box(&m, dims, lo, sub_dims);
        if cfg.keep_largest {
            let c = keep_largest_component(&mut sub, sub_dims);
            // Boundary noise makes specks; a piece this large is a second
            // organ or a split one, which the user should hear about.
            if c.largest_other as f64 >= 0.1 * c.kept as f64 {
                let share = 100.0 * c.largest_other as f64 / c.kept as f64;
                let dropped = if c.others == 1 {
                    format!("dropped one other of {} voxels", c.largest_other)
                } else {
                    format!(
                        "dropped {} others of {} voxels in all, the largest of {} voxels",
                        c.others, c.others_voxels, c.largest_other
                    )
                };
                tracing::warn!(
                    "{name}: kept the largest connected component ({} voxels); {dropped} \
                     ({share:.0} % of the kept one's size)",
                    c.kept
                );
            }
        }
        if cfg.fill_holes {
            let filled = fill_holes(&mut sub, sub_dims);
            // Filled pinholes are noise; a cavity this large (a hollow
            // organ, an inverted wall) changes the shape analysed. (The
            // mask is only counted when something was filled.)
            let set = if filled > 0 {
                sub.iter().filter(|&&v| v != 0).count() - filled
            } else {
                0
            };
            if filled > 0 && filled as f64 >= 0.1 * set as f64 {
                tracing::warn!(
                    "{name}: filled {filled} voxels of enclosed cavities ({:.0} % of the mask's \
                     {set}): the organ is analysed as solid",
                    100.0 * filled as f64 / set as f64
                );
            }
        }
        for i in 0..sub_dims[0] {
            for j in 0..sub_dims[1] {
                let src = (i * sub_dims[1] + j) * sub_dims[2];
                let dst = ((i + lo[0]) * dims[1] + j + lo[1]) * dims[2] + lo[2];
                m[dst..dst + sub_dims[2]].copy_from_slice(&sub[src..src + sub_dims[2]]);
            }
        }
    }
    let mask = from_flat(grid, m);
    // An organ cropped tightly touches the border in patches (an ellipsoid
    // cut at 80 % of each semi-axis covers 44 % of its box's faces, one
    // cropped at its extent ~1 %); an inverted mask covers all of it (its
    // background is kept and the organ filled as a hole), as does an image
    // of ones. Marching cubes would mesh the field of view as a box.
    let (set, total) = mask.border_counts();
    if set as f64 > cfg.max_border_fraction * total as f64 {
        return Err(VolumeError::FillsBorder {
            source_name: name.to_string(),
            set,
            total,
            percent: 100.0 * set as f64 / total as f64,
        });
    }
    Ok(mask)
}

/// Half-open box [lo, hi) holding every set voxel, grown by one voxel and
/// clipped to the image (the mask is not empty).
fn bounding_box(m: &[u8], dims: [usize; 3]) -> ([usize; 3], [usize; 3]) {
    let mut lo = dims;
    let mut hi = [0usize; 3];
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            let row = &m[(i * dims[1] + j) * dims[2]..(i * dims[1] + j + 1) * dims[2]];
            if let (Some(a), Some(b)) = (
                row.iter().position(|&v| v != 0),
                row.iter().rposition(|&v| v != 0),
            ) {
                lo = [lo[0].min(i), lo[1].min(j), lo[2].min(a)];
                hi = [hi[0].max(i), hi[1].max(j), hi[2].max(b)];
            }
        }
    }
    let lo = [
        lo[0].saturating_sub(1),
        lo[1].saturating_sub(1),
        lo[2].saturating_sub(1),
    ];
    let hi = [
        (hi[0] + 2).min(dims[0]),
        (hi[1] + 2).min(dims[1]),
        (hi[2] + 2).min(dims[2]),
    ];
    (lo, hi)
}

/// The box of `m` starting at `lo` with shape `sub`, C order.
fn copy_box(m: &[u8], dims: [usize; 3], lo: [usize; 3], sub: [usize; 3]) -> Vec<u8> {
    let mut out = Vec::with_capacity(sub[0] * sub[1] * sub[2]);
    for i in 0..sub[0] {
        for j in 0..sub[1] {
            let src = ((i + lo[0]) * dims[1] + j + lo[1]) * dims[2] + lo[2];
            out.extend_from_slice(&m[src..src + sub[2]]);
        }
    }
    out
}

/// Builds a mask from C-order flat data.
fn from_flat(grid: Grid, m: Vec<u8>) -> Mask {
    let d = grid.dims;
    // Length always equals the grid size here.
    let data = Array3::from_shape_vec((d[0], d[1], d[2]), m)
        .unwrap_or_else(|_| Array3::zeros((d[0], d[1], d[2])));
    Volume { grid, data }
}

/// In-grid neighbours of flat index `p` along the 6 axis directions.
fn for_each_face_neighbour(p: usize, dims: [usize; 3], mut f: impl FnMut(usize)) {
    let [nx, ny, nz] = dims;
    let k = p % nz;
    let j = (p / nz) % ny;
    let i = p / (ny * nz);
    let sj = nz;
    let si = ny * nz;
    if i > 0 {
        f(p - si);
    }
    if i + 1 < nx {
        f(p + si);
    }
    if j > 0 {
        f(p - sj);
    }
    if j + 1 < ny {
        f(p + sj);
    }
    if k > 0 {
        f(p - 1);
    }
    if k + 1 < nz {
        f(p + 1);
    }
}

/// Maximal runs of voxels of one value along k, row by row: row r = i * ny + j
/// holds `runs[row[r]..row[r + 1]]`, each run the half-open k range [a, b).
/// Connected components are found on runs, not voxels: a row holds a few
/// runs, so the searches touch thousands of items instead of ~10^5 voxels.
struct Runs {
    runs: Vec<[u32; 2]>,
    row: Vec<u32>,
}

impl Runs {
    /// The runs of voxels whose value `(v != 0) == set` in `m` (C order, `dims`).
    fn of(m: &[u8], dims: [usize; 3], set: bool) -> Runs {
        let nz = dims[2];
        let mut runs = Vec::new();
        let mut row = Vec::with_capacity(dims[0] * dims[1] + 1);
        for line in m.chunks_exact(nz) {
            row.push(runs.len() as u32);
            let mut k = 0;
            while k < nz {
                if (line[k] != 0) != set {
                    k += 1;
                    continue;
                }
                let a = k;
                while k < nz && (line[k] != 0) == set {
                    k += 1;
                }
                runs.push([a as u32, k as u32]);
            }
        }
        row.push(runs.len() as u32);
        Runs { runs, row }
    }

    fn of_row(&self, r: usize) -> std::ops::Range<usize> {
        self.row[r] as usize..self.row[r + 1] as usize
    }

    /// Component of every run (a representative run index), 6-connected:
    /// runs of face-neighbour rows that share a k are joined.
    fn components(&self, dims: [usize; 3]) -> Vec<u32> {
        let (nx, ny) = (dims[0], dims[1]);
        let mut parent: Vec<u32> = (0..self.runs.len() as u32).collect();
        fn find(parent: &mut [u32], mut x: u32) -> u32 {
            while parent[x as usize] != x {
                let up = parent[parent[x as usize] as usize];
                parent[x as usize] = up; // path halving
                x = up;
            }
            x
        }
        // Each pair of neighbouring rows once: (i, j + 1) and (i + 1, j).
        let later = [(0, 1), (1, 0)];
        for i in 0..nx {
            for j in 0..ny {
                let r = i * ny + j;
                for (di, dj) in later {
                    let (i2, j2) = (i + di, j + dj);
                    if i2 >= nx || j2 >= ny {
                        continue;
                    }
                    let r2 = i2 * ny + j2;
                    for x in self.of_row(r) {
                        let [a, b] = self.runs[x];
                        for y in self.of_row(r2) {
                            let [c, d] = self.runs[y];
                            if c < b && a < d {
                                let (rx, ry) =
                                    (find(&mut parent, x as u32), find(&mut parent, y as u32));
                                parent[rx.max(ry) as usize] = rx.min(ry);
                            }
                        }
                    }
                }
            }
        }
        (0..self.runs.len() as u32)
            .map(|x| find(&mut parent, x))
            .collect()
    }

    /// Writes `value` over the voxels of run x.
    fn fill(&self, m: &mut [u8], nz: usize, r: usize, x: usize, value: u8) {
        let [a, b] = self.runs[x];
        m[r * nz + a as usize..r * nz + b as usize].fill(value);
    }
}

/// Zeroes every 6-connected component but the largest (the one holding the
/// first voxel in C order on ties).
fn keep_largest_component(m: &mut [u8], dims: [usize; 3]) -> Components {
    let runs = Runs::of(m, dims, true);
    let comp = runs.components(dims);
    let mut size = vec![0usize; comp.len()];
    for (x, &c) in comp.iter().enumerate() {
        size[c as usize] += (runs.runs[x][1] - runs.runs[x][0]) as usize;
    }
    // Representatives are their component's first run: ties go to the earliest.
    let Some(best) = (0..comp.len()).max_by_key(|&c| (size[c], usize::MAX - c)) else {
        return Components::default();
    };
    let mut out = Components {
        kept: size[best],
        ..Components::default()
    };
    for (c, &n) in size.iter().enumerate() {
        if c != best && n > 0 {
            out.others += 1;
            out.others_voxels += n;
            out.largest_other = out.largest_other.max(n);
        }
    }
    for r in 0..dims[0] * dims[1] {
        for x in runs.of_row(r) {
            if comp[x] as usize != best {
                runs.fill(m, dims[2], r, x, 0);
            }
        }
    }
    out
}

/// Sizes (voxels) of the components `keep_largest_component` kept and dropped.
#[derive(Debug, Default)]
struct Components {
    kept: usize,
    /// Number of components dropped.
    others: usize,
    /// Their voxels in all.
    others_voxels: usize,
    /// Voxels of the largest one dropped.
    largest_other: usize,
}

/// Sets background voxels not face-connected (6-connected) to the image
/// border. A pocket that reaches the outside only through an edge or a
/// corner is filled: marching cubes closes such a pocket into a separate
/// surface, which the quad remeshing of the reference frame refuses (boundary
/// noise makes them).
/// Returns the number of voxels filled.
fn fill_holes(m: &mut [u8], dims: [usize; 3]) -> usize {
    let [nx, ny, nz] = dims;
    let runs = Runs::of(m, dims, false);
    let comp = runs.components(dims);
    let mut outside = vec![false; comp.len()];
    for r in 0..nx * ny {
        let (i, j) = (r / ny, r % ny);
        let border_row = i == 0 || j == 0 || i + 1 == nx || j + 1 == ny;
        for x in runs.of_row(r) {
            let [a, b] = runs.runs[x];
            if border_row || a == 0 || b as usize == nz {
                outside[comp[x] as usize] = true;
            }
        }
    }
    let mut filled = 0;
    for r in 0..nx * ny {
        for x in runs.of_row(r) {
            if !outside[comp[x] as usize] {
                let [a, b] = runs.runs[x];
                filled += (b - a) as usize;
                runs.fill(m, nz, r, x, 1);
            }
        }
    }
    filled
}

/// The mask cut to the bounding box of its set voxels grown by one voxel
/// (clipped to the image), with the grid origin moved accordingly: the same
/// voxels on the same lattice, so erosion, PCA and the median are unchanged
/// while costing the box instead of the image. An empty mask is returned as is.
pub fn crop_to_content(mask: &Mask) -> Mask {
    let dims = mask.grid.dims;
    let m: Vec<u8> = mask.data.iter().map(|&v| (v != 0) as u8).collect();
    if !m.contains(&1) {
        return mask.clone();
    }
    let (lo, hi) = bounding_box(&m, dims);
    let sub = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    let mut grid = mask.grid.clone();
    let o = grid.to_world(crate::Vec3::new(lo[0] as f64, lo[1] as f64, lo[2] as f64));
    for a in 0..3 {
        grid.affine[(a, 3)] = o[a];
    }
    grid.dims = sub;
    from_flat(grid, copy_box(&m, dims, lo, sub))
}

/// Erodes the mask `steps` times with the 6-connected cross: a voxel stays
/// when it and its 6 face neighbours are set. Voxels outside the image count
/// as background, so a mask touching the border erodes there too. Stops once
/// the mask is empty (any step count then costs at most half the largest
/// dimension in passes).
pub fn erode(mask: &Mask, steps: usize) -> Mask {
    let dims = mask.grid.dims;
    let mut cur: Vec<u8> = mask.data.iter().map(|&v| (v != 0) as u8).collect();
    let [nx, ny, nz] = dims;
    for _ in 0..steps {
        if !cur.contains(&1) {
            break;
        }
        let mut next = vec![0u8; cur.len()];
        for (p, out) in next.iter_mut().enumerate() {
            if cur[p] == 0 {
                continue;
            }
            let k = p % nz;
            let j = (p / nz) % ny;
            let i = p / (ny * nz);
            if i == 0 || j == 0 || k == 0 || i + 1 == nx || j + 1 == ny || k + 1 == nz {
                continue;
            }
            let mut all = true;
            for_each_face_neighbour(p, dims, |q| all &= cur[q] != 0);
            *out = all as u8;
        }
        cur = next;
    }
    from_flat(mask.grid.clone(), cur)
}
