//! Voxel grids in world millimetres: the grid geometry (shape + affine), typed
//! volumes on it, NIfTI I/O, mask cleanup, morphology and PCA.

pub mod displacement;
pub mod mask;
pub mod nifti_io;
pub mod pca;

use crate::Vec3;
use nalgebra::Matrix4;
use ndarray::Array3;

pub use displacement::{
    boundary_displacement_mm, drift_voxels, holds, resample_nearest, shifted, voxel_centroid,
};
pub use mask::{
    clean_binary_mask, clean_mask, clean_mask_named, crop_to_content, erode, read_mask, MaskConfig,
};
pub use nifti_io::{
    read_image, write_volume, write_volume_coded, Image, NiftiError, SpaceCodes, VoxelType,
};
pub use pca::{median_centre, pca_poles, Poles};

/// Errors of the volume stage (reading and cleaning a mask).
#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    /// Reading the NIfTI file failed.
    #[error(transparent)]
    Nifti(#[from] NiftiError),
    /// No voxel survives thresholding.
    #[error("{0}: the mask is empty (no voxel above threshold)")]
    EmptyMask(String),
    /// The mask vanishes under erosion.
    #[error("{source_name}: the mask erodes to nothing after {steps} erosion step(s)")]
    ErodesToNothing {
        /// Name of the mask (file or frame).
        source_name: String,
        /// Erosion steps requested.
        steps: usize,
    },
    /// The kept component covers most of the image border: an inverted mask
    /// (organ = 0) or not a segmentation (a tightly cropped organ touches the
    /// border only in small patches).
    #[error(
        "{source_name}: the mask covers {percent:.0} % of the image border ({set} of {total} \
         border voxels): it looks inverted (organ = 0, background = 1) or is not a \
         segmentation"
    )]
    FillsBorder {
        /// Name of the mask (file or frame).
        source_name: String,
        /// Border voxels set after the cleanup.
        set: usize,
        /// Border voxels of the image.
        total: usize,
        /// 100 set / total.
        percent: f64,
    },
    /// Fewer than 3 voxels along an axis: a slice or a slab, not a volume
    /// (it could only erode to nothing, and every voxel is on the border).
    #[error(
        "{source_name}: a 2D image ({}x{}x{} voxels, fewer than 3 along an axis): a 3D mask \
         is needed; stack the slices into one volume",
        dims[0],
        dims[1],
        dims[2]
    )]
    TwoDimensional {
        /// Name of the mask (file or frame).
        source_name: String,
        /// The image's dimensions.
        dims: [usize; 3],
    },
    /// Some voxels are NaN or infinite.
    #[error("{source_name}: {count} voxel(s) are NaN or infinite, e.g. voxel {first:?}")]
    NonFinite {
        /// Name of the mask (file or frame).
        source_name: String,
        /// How many voxels are not finite.
        count: usize,
        /// Index of the first one.
        first: [usize; 3],
    },
}
/// Geometry of a voxel grid: its shape and the voxel-index -> world (mm) affine.
///
/// Voxel (i, j, k) has its centre at `affine * (i, j, k, 1)`, as in NIfTI.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// Number of voxels along i, j, k.
    pub dims: [usize; 3],
    /// Voxel index -> world millimetres (homogeneous 4x4, last row 0 0 0 1).
    pub affine: Matrix4<f64>,
}

impl Grid {
    /// An axis-aligned grid with the given spacing whose voxel (0,0,0) is at `origin`.
    pub fn axis_aligned(dims: [usize; 3], spacing: [f64; 3], origin: Vec3) -> Self {
        let mut affine = Matrix4::identity();
        for a in 0..3 {
            affine[(a, a)] = spacing[a];
            affine[(a, 3)] = origin[a];
        }
        Grid { dims, affine }
    }

    /// Total number of voxels.
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// True when the grid holds no voxel.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Voxel spacing in mm along each index axis (norms of the affine columns).
    pub fn spacing(&self) -> [f64; 3] {
        let c = |a: usize| {
            (self.affine[(0, a)].powi(2)
                + self.affine[(1, a)].powi(2)
                + self.affine[(2, a)].powi(2))
            .sqrt()
        };
        [c(0), c(1), c(2)]
    }

    /// Largest |cosine| of the angle between two index axes in world space:
    /// 0 for every qform and for sforms without shear.
    pub fn shear(&self) -> f64 {
        let lin = self.affine.fixed_view::<3, 3>(0, 0);
        let sp = self.spacing();
        let mut worst = 0.0f64;
        for a in 0..3 {
            for b in 0..a {
                worst = worst.max(lin.column(a).dot(&lin.column(b)).abs() / (sp[a] * sp[b]));
            }
        }
        worst
    }

    /// World position (mm) of a continuous voxel index.
    pub fn to_world(&self, ijk: Vec3) -> Vec3 {
        let h = self.affine * nalgebra::Vector4::new(ijk.x, ijk.y, ijk.z, 1.0);
        Vec3::new(h.x, h.y, h.z)
    }

    /// Continuous voxel index of a world position; `None` if the affine is singular.
    pub fn to_index(&self, world: Vec3) -> Option<Vec3> {
        let inv = self.affine.try_inverse()?;
        let h = inv * nalgebra::Vector4::new(world.x, world.y, world.z, 1.0);
        Some(Vec3::new(h.x, h.y, h.z))
    }

    /// Volume of one voxel in mm^3 (absolute determinant of the linear part).
    pub fn voxel_volume_mm3(&self) -> f64 {
        self.affine.fixed_view::<3, 3>(0, 0).determinant().abs()
    }
}

/// A scalar field on a [`Grid`]; `data[[i, j, k]]` is voxel (i, j, k).
#[derive(Debug, Clone, PartialEq)]
pub struct Volume<T> {
    /// Geometry of the samples.
    pub grid: Grid,
    /// Samples, shape `grid.dims`.
    pub data: Array3<T>,
}

impl<T: Clone> Volume<T> {
    /// A volume filled with `value`.
    pub fn filled(grid: Grid, value: T) -> Self {
        let data = Array3::from_elem((grid.dims[0], grid.dims[1], grid.dims[2]), value);
        Volume { grid, data }
    }
}

/// A binary organ mask: 1 inside, 0 outside.
pub type Mask = Volume<u8>;

impl Mask {
    /// Number of voxels set.
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&v| v != 0).count()
    }

    /// Organ volume in millilitres (voxel count x voxel volume).
    pub fn volume_ml(&self) -> f64 {
        self.count() as f64 * self.grid.voxel_volume_mm3() / 1000.0
    }

    /// The same voxels stored in another order: new index axis `a` is old
    /// axis `axes[a]`, reversed where `flip[a]`; the affine follows, so every
    /// voxel keeps its world position (what another writer may store).
    /// `None` when `axes` is not a permutation of 0, 1, 2.
    pub fn restored(&self, axes: [usize; 3], flip: [bool; 3]) -> Option<Mask> {
        let mut seen = [false; 3];
        for &a in &axes {
            *seen.get_mut(a)? = true;
        }
        if !seen.iter().all(|&s| s) {
            return None;
        }
        let old = self.grid.dims;
        let dims = axes.map(|a| old[a]);
        // old index = P new + t
        let mut p = nalgebra::Matrix4::zeros();
        p[(3, 3)] = 1.0;
        for (a, &o) in axes.iter().enumerate() {
            p[(o, a)] = if flip[a] { -1.0 } else { 1.0 };
            p[(o, 3)] = if flip[a] { (old[o] - 1) as f64 } else { 0.0 };
        }
        let data = Array3::from_shape_fn((dims[0], dims[1], dims[2]), |(i, j, k)| {
            let n = [i, j, k];
            let mut o = [0usize; 3];
            for a in 0..3 {
                o[axes[a]] = if flip[a] { dims[a] - 1 - n[a] } else { n[a] };
            }
            self.data[o]
        });
        Some(Volume {
            grid: Grid {
                dims,
                affine: self.grid.affine * p,
            },
            data,
        })
    }

    /// True when a voxel on a face of the image is set: the organ may be cut
    /// by the field of view.
    pub fn touches_border(&self) -> bool {
        self.border_counts().0 > 0
    }

    /// (set, total) voxels on the faces of the image, each voxel counted
    /// once (edges and corners belong to one face only).
    pub fn border_counts(&self) -> (usize, usize) {
        use ndarray::s;
        let [nx, ny, nz] = self.grid.dims;
        if nx * ny * nz == 0 {
            return (0, 0);
        }
        let set = |v: ndarray::ArrayView<u8, _>| v.iter().filter(|&&x| x != 0).count();
        // Interior index ranges (empty for a dimension of 1 or 2).
        let (ix, iy) = (
            1..nx.saturating_sub(1).max(1),
            1..ny.saturating_sub(1).max(1),
        );
        let mut n = 0;
        for i in dedup_ends(nx) {
            n += set(self.data.slice(s![i, .., ..]));
        }
        for j in dedup_ends(ny) {
            n += set(self.data.slice(s![ix.clone(), j, ..]));
        }
        for k in dedup_ends(nz) {
            n += set(self.data.slice(s![ix.clone(), iy.clone(), k]));
        }
        let interior = nx.saturating_sub(2) * ny.saturating_sub(2) * nz.saturating_sub(2);
        (n, nx * ny * nz - interior)
    }
}

/// The first and last index of a dimension of `n` >= 1 voxels (one when n = 1).
fn dedup_ends(n: usize) -> Vec<usize> {
    if n > 1 {
        vec![0, n - 1]
    } else {
        vec![0]
    }
}
