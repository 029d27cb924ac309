//! MRD image <-> organflow volume: geometry and samples.
//!
//! Geometry convention. MRD gives, in patient LPS millimetres, `position` = the
//! centre of the imaged volume and unit direction cosines `read_dir`, `phase_dir`,
//! `slice_dir` of the data's x, y, z axes; spacing is `field_of_view / matrix_size`.
//! Voxel (i, j, k) (x fastest) has its centre at
//!   `p_lps = position + sum_a (idx_a - (n_a - 1) / 2) * spacing_a * dir_a`,
//! so the voxel centres span `fov - spacing` symmetrically about `position`.
//! organflow grids are NIfTI-like RAS, so the affine is `diag(-1, -1, 1)` times
//! that LPS map (the same flip dcm2niix applies): an MRD frame and the NIfTI a
//! converter writes of it land on the same world coordinates.

use super::message::{DataType, ImageHeader, MrdImage};
use crate::volume::{Grid, Image, Volume, VoxelType};
use crate::Vec3;
use nalgebra::{Matrix3, Matrix4, Vector3};

/// Duration of one MRD time-stamp tick, seconds.
pub const TICK_S: f64 = 0.0025;

/// LPS <-> RAS: flip x and y.
fn lps_flip() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0))
}

fn vec3(a: [f32; 3]) -> Vector3<f64> {
    Vector3::new(a[0] as f64, a[1] as f64, a[2] as f64)
}

/// The voxel grid (RAS world mm) of an image header; see the module doc.
pub fn grid_from_header(h: &ImageHeader) -> Result<Grid, String> {
    let dims = h.matrix_size.map(|n| n as usize);
    if dims.contains(&0) {
        return Err(format!(
            "matrix_size {:?} has a zero dimension",
            h.matrix_size
        ));
    }
    let dirs = [h.read_dir, h.phase_dir, h.slice_dir];
    let mut lin = Matrix3::zeros();
    for a in 0..3 {
        let fov = h.field_of_view[a] as f64;
        if !(fov.is_finite() && fov > 0.0) {
            return Err(format!(
                "field_of_view {:?} must be positive",
                h.field_of_view
            ));
        }
        let d = vec3(dirs[a]);
        let norm = d.norm();
        if !(norm.is_finite() && norm > 1e-6) {
            return Err(format!(
                "direction cosines {:?} are not a direction",
                dirs[a]
            ));
        }
        lin.set_column(a, &(d / norm * (fov / dims[a] as f64)));
    }
    let p = vec3(h.position);
    if !p.iter().all(|v| v.is_finite()) || lin.determinant().abs() < 1e-9 {
        return Err("position or direction cosines are degenerate".into());
    }
    let half = Vector3::new(
        (dims[0] - 1) as f64 / 2.0,
        (dims[1] - 1) as f64 / 2.0,
        (dims[2] - 1) as f64 / 2.0,
    );
    let origin_lps = p - lin * half;
    let mut affine = Matrix4::identity();
    affine
        .fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(lps_flip() * lin));
    affine
        .fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&(lps_flip() * origin_lps));
    Ok(Grid { dims, affine })
}

/// Sets `matrix_size`, `field_of_view`, `position` and the direction cosines of
/// `h` to describe `grid` (the inverse of [`grid_from_header`]). Fails when a
/// dimension exceeds u16 or the grid axes are not orthogonal (MRD cannot shear).
#[allow(clippy::needless_range_loop)] // axis a indexes dims, spacing, columns and dirs together
pub fn set_header_geometry(h: &mut ImageHeader, grid: &Grid) -> Result<(), String> {
    let lin = lps_flip() * grid.affine.fixed_view::<3, 3>(0, 0);
    let sp = grid.spacing();
    let mut dirs = [[0f32; 3]; 3];
    for a in 0..3 {
        let n = u16::try_from(grid.dims[a])
            .map_err(|_| format!("dimension {} over 65535", grid.dims[a]))?;
        h.matrix_size[a] = n;
        h.field_of_view[a] = (sp[a] * n as f64) as f32;
        let d = lin.column(a) / sp[a];
        dirs[a] = [d.x as f32, d.y as f32, d.z as f32];
    }
    if grid.shear() > 1e-6 {
        return Err("grid axes are not orthogonal".into());
    }
    [h.read_dir, h.phase_dir, h.slice_dir] = dirs;
    let centre = grid.to_world(Vec3::new(
        (grid.dims[0] as f64 - 1.0) / 2.0,
        (grid.dims[1] as f64 - 1.0) / 2.0,
        (grid.dims[2] as f64 - 1.0) / 2.0,
    ));
    let c = lps_flip() * centre;
    h.position = [c.x as f32, c.y as f32, c.z as f32];
    Ok(())
}

/// Why an image cannot be a frame: `None` for a supported 3D single-channel real image.
pub fn unsupported_reason(h: &ImageHeader) -> Option<String> {
    let Some(dt) = DataType::from_code(h.data_type) else {
        return Some(format!("unknown data_type {}", h.data_type));
    };
    if dt.is_complex() {
        return Some(format!(
            "complex data ({dt:?}) is not a mask: send magnitude or a label image"
        ));
    }
    if h.channels != 1 {
        return Some(format!(
            "{} channels: send one coil-combined channel",
            h.channels
        ));
    }
    if h.matrix_size[2] <= 1 {
        return Some(format!(
            "2D image (matrix_size {:?}): frames must be 3D volumes",
            h.matrix_size
        ));
    }
    None
}

fn decode_samples(dt: DataType, bytes: &[u8]) -> Vec<f64> {
    fn each<const N: usize>(bytes: &[u8], f: impl Fn([u8; N]) -> f64) -> Vec<f64> {
        bytes
            .chunks_exact(N)
            .map(|c| {
                let mut b = [0u8; N];
                b.copy_from_slice(c);
                f(b)
            })
            .collect()
    }
    match dt {
        DataType::UShort => each(bytes, |b| u16::from_le_bytes(b) as f64),
        DataType::Short => each(bytes, |b| i16::from_le_bytes(b) as f64),
        DataType::UInt => each(bytes, |b| u32::from_le_bytes(b) as f64),
        DataType::Int => each(bytes, |b| i32::from_le_bytes(b) as f64),
        DataType::Float => each(bytes, |b| f32::from_le_bytes(b) as f64),
        DataType::Double => each(bytes, f64::from_le_bytes),
        // Refused by `unsupported_reason`; decoded as interleaved re/im if ever asked.
        DataType::CxFloat => each(bytes, |b| f32::from_le_bytes(b) as f64),
        DataType::CxDouble => each(bytes, f64::from_le_bytes),
    }
}

fn voxel_type(dt: DataType) -> VoxelType {
    match dt {
        DataType::UShort => VoxelType::U16,
        DataType::Short => VoxelType::I16,
        DataType::UInt => VoxelType::U32,
        DataType::Int => VoxelType::I32,
        DataType::Float | DataType::CxFloat => VoxelType::F32,
        DataType::Double | DataType::CxDouble => VoxelType::F64,
    }
}

/// The organflow image of a supported MRD image (the same value `read_image`
/// gives for a NIfTI of the frame: f64 samples, on-wire voxel type).
pub fn image_from_mrd(img: &MrdImage) -> Result<Image, String> {
    if let Some(reason) = unsupported_reason(&img.header) {
        return Err(reason);
    }
    let dt = DataType::from_code(img.header.data_type).ok_or("unknown data_type")?;
    let grid = grid_from_header(&img.header)?;
    let expected = grid.len() * dt.sample_bytes();
    if img.data.len() != expected {
        return Err(format!(
            "image data has {} bytes, header needs {expected}",
            img.data.len()
        ));
    }
    let [nx, ny, nz] = grid.dims;
    let data = ndarray::Array3::from_shape_vec(
        ndarray::ShapeBuilder::f((nx, ny, nz)),
        decode_samples(dt, &img.data),
    )
    .map_err(|e| e.to_string())?;
    Ok(Image {
        volume: Volume { grid, data },
        voxel_type: voxel_type(dt),
        scaled: false,
        volumes_in_file: 1,
        space_codes: Default::default(),
        other_qform: None,
        warnings: Vec::new(),
    })
}

/// An MRD image of `volume` with samples converted to `dt` (a real type), x
/// fastest; `header` supplies the non-geometric fields (time stamp, indices...).
pub fn mrd_from_volume<T: Copy + Into<f64>>(
    volume: &Volume<T>,
    dt: DataType,
    header: ImageHeader,
) -> Result<MrdImage, String> {
    if dt.is_complex() {
        return Err("complex output is not supported".into());
    }
    let mut h = header;
    set_header_geometry(&mut h, &volume.grid)?;
    h.version = 1;
    h.data_type = dt.code();
    h.channels = 1;
    h.attribute_string_len = 0;
    let [nx, ny, nz] = volume.grid.dims;
    let mut data = Vec::with_capacity(volume.grid.len() * dt.sample_bytes());
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let v: f64 = volume.data[[i, j, k]].into();
                match dt {
                    DataType::UShort => data.extend((v as u16).to_le_bytes()),
                    DataType::Short => data.extend((v as i16).to_le_bytes()),
                    DataType::UInt => data.extend((v as u32).to_le_bytes()),
                    DataType::Int => data.extend((v as i32).to_le_bytes()),
                    DataType::Float => data.extend((v as f32).to_le_bytes()),
                    DataType::Double | DataType::CxFloat | DataType::CxDouble => {
                        data.extend(v.to_le_bytes())
                    }
                }
            }
        }
    }
    Ok(MrdImage {
        header: h,
        attributes: String::new(),
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(matrix: [u16; 3], fov: [f32; 3]) -> ImageHeader {
        ImageHeader {
            matrix_size: matrix,
            field_of_view: fov,
            channels: 1,
            data_type: DataType::UShort.code(),
            read_dir: [1.0, 0.0, 0.0],
            phase_dir: [0.0, 1.0, 0.0],
            slice_dir: [0.0, 0.0, 1.0],
            ..Default::default()
        }
    }

    #[test]
    fn hand_computed_voxel_positions() {
        // Oblique frame: read along LPS +y, phase along LPS -x, slice along +z.
        let mut h = header([4, 6, 8], [8.0, 9.0, 16.0]);
        h.position = [10.0, 20.0, -30.0];
        h.read_dir = [0.0, 1.0, 0.0];
        h.phase_dir = [-1.0, 0.0, 0.0];
        let g = grid_from_header(&h).unwrap();
        assert_eq!(g.spacing(), [2.0, 1.5, 2.0]);
        // Voxel (0,0,0): LPS = centre - 1.5*2*read - 2.5*1.5*phase - 3.5*2*slice
        //   = (10 + 3.75, 20 - 3, -30 - 7) = (13.75, 17, -37); RAS flips x, y.
        let p = g.to_world(Vec3::zeros());
        assert!((p - Vec3::new(-13.75, -17.0, -37.0)).norm() < 1e-9, "{p}");
        // The centre of the index box is the MRD position (in RAS).
        let c = g.to_world(Vec3::new(1.5, 2.5, 3.5));
        assert!((c - Vec3::new(-10.0, -20.0, -30.0)).norm() < 1e-9, "{c}");
        let mut back = ImageHeader::default();
        set_header_geometry(&mut back, &g).unwrap();
        assert_eq!(back.position, h.position);
        assert_eq!(back.read_dir, h.read_dir);
        assert_eq!(back.phase_dir, h.phase_dir);
        assert_eq!(back.field_of_view, h.field_of_view);
    }

    #[test]
    fn refused_images_say_why() {
        let mut h = header([4, 4, 1], [4.0; 3]);
        assert!(unsupported_reason(&h).unwrap().contains("2D"));
        h.matrix_size[2] = 4;
        assert!(unsupported_reason(&h).is_none());
        h.data_type = DataType::CxFloat.code();
        assert!(unsupported_reason(&h).unwrap().contains("complex"));
        h.data_type = DataType::Float.code();
        h.channels = 2;
        assert!(unsupported_reason(&h).unwrap().contains("channels"));
        let mut z = header([4, 4, 4], [0.0, 4.0, 4.0]);
        assert!(grid_from_header(&z).unwrap_err().contains("field_of_view"));
        z.field_of_view = [4.0; 3];
        z.slice_dir = [0.0; 3];
        assert!(grid_from_header(&z).unwrap_err().contains("direction"));
    }
}
