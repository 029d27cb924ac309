//! NIfTI-1 reading and writing (`.nii`, `.nii.gz`).
//!
//! The header is parsed by the `nifti` crate; the voxel data are decoded here so
//! that every size is validated against the header *before* anything is allocated.

use super::{Grid, Volume};
use crate::Vec3;
use nalgebra::{Matrix3, Matrix4, Quaternion, UnitQuaternion, Vector3};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Largest voxel count accepted from a header (2^31).
pub const MAX_VOXELS: u64 = 1 << 31;

/// Errors of NIfTI I/O; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum NiftiError {
    /// The file could not be opened or read.
    #[error("{path}: {cause}")]
    Io {
        /// File concerned.
        path: PathBuf,
        /// Underlying error.
        cause: std::io::Error,
    },
    /// The file is not a valid NIfTI-1 image.
    #[error("{path}: {reason}")]
    Invalid {
        /// File concerned.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// On-disk voxel type of an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VoxelType {
    /// unsigned 8-bit
    U8,
    /// signed 8-bit
    I8,
    /// unsigned 16-bit
    U16,
    /// signed 16-bit
    I16,
    /// unsigned 32-bit
    U32,
    /// signed 32-bit
    I32,
    /// 32-bit float
    F32,
    /// 64-bit float
    F64,
}

impl VoxelType {
    fn from_code(code: i16) -> Option<Self> {
        Some(match code {
            2 => VoxelType::U8,
            256 => VoxelType::I8,
            512 => VoxelType::U16,
            4 => VoxelType::I16,
            768 => VoxelType::U32,
            8 => VoxelType::I32,
            16 => VoxelType::F32,
            64 => VoxelType::F64,
            _ => return None,
        })
    }

    fn code(self) -> i16 {
        match self {
            VoxelType::U8 => 2,
            VoxelType::I8 => 256,
            VoxelType::U16 => 512,
            VoxelType::I16 => 4,
            VoxelType::U32 => 768,
            VoxelType::I32 => 8,
            VoxelType::F32 => 16,
            VoxelType::F64 => 64,
        }
    }

    /// Bytes per voxel.
    pub fn size(self) -> usize {
        match self {
            VoxelType::U8 | VoxelType::I8 => 1,
            VoxelType::U16 | VoxelType::I16 => 2,
            VoxelType::U32 | VoxelType::I32 | VoxelType::F32 => 4,
            VoxelType::F64 => 8,
        }
    }

    /// True for floating-point types (masks are thresholded at 0.5 rather than != 0).
    pub fn is_float(self) -> bool {
        matches!(self, VoxelType::F32 | VoxelType::F64)
    }
}

/// The NIfTI `sform_code` and `qform_code` of an image: which world frame its
/// affines are in (0 none, 1 scanner, 2 aligned to another image, 3 Talairach,
/// 4 MNI 152).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SpaceCodes {
    /// sform_code (0: no sform).
    pub sform: i16,
    /// qform_code (0: no qform).
    pub qform: i16,
}

impl SpaceCodes {
    /// Both codes "aligned" (2): what [`write_volume`] declares.
    pub const ALIGNED: SpaceCodes = SpaceCodes { sform: 2, qform: 2 };

    /// The codes of an image on a grid derived from this one's (the same world
    /// frame, e.g. the solver grid of a mask): the input's sform code (else its
    /// qform code, which then gave the affine) for the sform, its qform code
    /// (else the sform's) for the qform, so that a reader preferring either
    /// takes the image in the input's frame; "aligned" (2) when it had neither.
    pub fn derived(self) -> SpaceCodes {
        let sform = [self.sform, self.qform]
            .into_iter()
            .find(|&c| c > 0)
            .unwrap_or(2);
        let qform = if self.qform > 0 { self.qform } else { sform };
        SpaceCodes { sform, qform }
    }
}

/// A scalar image as read from disk, with scl_slope/scl_inter applied.
#[derive(Debug, Clone)]
pub struct Image {
    /// Samples (first volume of a 4D file) as f64.
    pub volume: Volume<f64>,
    /// On-disk voxel type.
    pub voxel_type: VoxelType,
    /// scl_slope / scl_inter changed the stored values (a slope other than 0
    /// or 1, or an intercept other than 0): the samples are real numbers
    /// whatever the voxel type (a probability map stored as 0-255 with
    /// slope 1/255).
    pub scaled: bool,
    /// Number of volumes in the file (`dim[4]`); only the first is read.
    pub volumes_in_file: usize,
    /// The header's sform/qform codes (all 0 for images not read from NIfTI).
    pub space_codes: SpaceCodes,
    /// The header's qform when the sform gave the grid's affine and the
    /// qform places the voxels elsewhere (a reader preferring the qform puts
    /// the image there): see [`Image::qform_of`].
    pub other_qform: Option<Matrix4<f64>>,
    /// What the reader warned about, in the words it logged (data beyond what
    /// the header declares, zero padding after the gzip stream), each naming
    /// the file: the streaming commands copy them into the run's notes.
    pub warnings: Vec<String>,
}

impl Image {
    /// Where the header's qform (when it places the voxels elsewhere than the
    /// affine used, [`Image::other_qform`]) places `grid`, a grid on this
    /// image's lattice (the same axes, whole or fractional voxel shifts): so
    /// that an image written on `grid` overlays this one also in a reader
    /// that prefers the qform.
    pub fn qform_of(&self, grid: &Grid) -> Option<Matrix4<f64>> {
        let q = self.other_qform?;
        let to_voxel = self.volume.grid.affine.try_inverse()?;
        Some(q * to_voxel * grid.affine)
    }
}

fn invalid(path: &Path, reason: impl Into<String>) -> NiftiError {
    NiftiError::Invalid {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn io_err(path: &Path, cause: std::io::Error) -> NiftiError {
    NiftiError::Io {
        path: path.to_path_buf(),
        cause,
    }
}

fn is_gz(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("gz"))
}

/// Reads the first 3D volume of a NIfTI-1 file (gzip detected from the magic bytes).
///
/// Every size is validated before allocation: dims of 0, more than 2^31 declared
/// voxels, data shorter than the header declares (all volumes), unsupported
/// datatypes, corrupt/truncated gzip and `.gz` files that are not gzip are errors
/// naming the file. A 4D file gives its first volume and a warning. Zero
/// bytes after the gzip stream are ignored with a warning; other trailing
/// bytes are an error.
pub fn read_image(path: &Path) -> Result<Image, NiftiError> {
    let image = read_nifti(path)?;
    if image.volumes_in_file > 1 {
        // Documented choice: a 4D file yields its first volume, with a warning.
        tracing::warn!(
            "{}: 4D image with {} volumes; using the first",
            path.display(),
            image.volumes_in_file
        );
    }
    Ok(image)
}

/// As [`read_image`], but a 4D file is not warned about: what to do with it
/// is the caller's choice (`volumes_in_file` tells; a sequence of frames
/// refuses it, so "using the first" would be untrue).
pub fn read_nifti(path: &Path) -> Result<Image, NiftiError> {
    let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
    read_image_bytes(path, &bytes)
}

/// As [`read_nifti`], from the file's bytes; `path` only names the source in errors.
pub fn read_image_bytes(path: &Path, bytes: &[u8]) -> Result<Image, NiftiError> {
    // Said first: "not gzip-compressed" or "truncated header" hid what it is.
    if bytes.is_empty() {
        return Err(invalid(path, EMPTY_FILE));
    }
    let gz = bytes.len() >= 2 && bytes[0] == 0x1f && bytes[1] == 0x8b;
    if is_gz(path) && !gz {
        return Err(invalid(path, "named .gz but not gzip-compressed"));
    }
    if gz {
        let mut dec = GzMembers::new(bytes);
        let mut head = vec![0u8; 352];
        dec.read_exact(&mut head).map_err(|e| {
            invalid(
                path,
                no_header(path, format!("corrupt or truncated gzip stream: {e}")),
            )
        })?;
        let layout = parse_header(path, &head)?;
        let gz_err =
            |e: std::io::Error| invalid(path, format!("corrupt or truncated gzip stream: {e}"));
        // Keep only the first volume in memory; count the rest. The buffer is
        // reserved once for what the header says, as far as the compressed
        // size can hold (deflate expands at most 1032:1, so a lying header
        // cannot make us reserve more), instead of growing by doubling: each
        // doubling copies and faults in fresh pages (~2x the volume's size).
        let declared = layout.data_end().saturating_sub(352);
        let possible = (bytes.len() as u64).saturating_mul(MAX_DEFLATE_RATIO);
        head.reserve_exact(declared.min(possible).min(MAX_RESERVE) as usize);
        (&mut dec)
            .take(layout.data_end().saturating_sub(352))
            .read_to_end(&mut head)
            .map_err(gz_err)?;
        // Draining to the end also verifies the gzip CRC.
        let rest = std::io::copy(&mut dec, &mut std::io::sink()).map_err(gz_err)?;
        let padding = check_trailing(path, dec.trailing())?;
        let total = head.len() as u64 + rest;
        let beyond = check_size(path, &layout, total)?;
        decode(
            path,
            &head,
            layout,
            padding.into_iter().chain(beyond).collect(),
        )
    } else {
        let layout = parse_header(path, bytes)?;
        let beyond = check_size(path, &layout, bytes.len() as u64)?;
        decode(path, bytes, layout, beyond.into_iter().collect())
    }
}

/// Largest expansion of deflate (a stream of maximal back-references).
const MAX_DEFLATE_RATIO: u64 = 1032;
/// Most bytes reserved up front for a gzip file's data (larger data grows the
/// buffer as it arrives).
const MAX_RESERVE: u64 = 1 << 30;

/// Why a file of no bytes is refused (an image file is never empty).
pub(crate) const EMPTY_FILE: &str = "empty file (0 bytes)";

/// `reason` for refusing a file whose start is no NIfTI-1 header, unless it
/// is named `.img` / `.img.gz`: then it is the data half of a .hdr/.img pair
/// (its first bytes are voxels; "sizeof_hdr is 0" told nothing).
pub(crate) fn no_header(path: &Path, reason: String) -> String {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    if name.ends_with(".img") || name.ends_with(".img.gz") {
        "the data half of an Analyze/NIfTI .hdr/.img pair, which is not read (its header is \
         in the .hdr): convert the pair to a single-file .nii"
            .into()
    } else {
        reason
    }
}

/// Logs `warning` and gives it back for [`Image::warnings`].
pub(crate) fn warned(warning: String) -> String {
    tracing::warn!("{warning}");
    warning
}

/// The members of a gzip file one after the other, as `gzip -d` reads them,
/// up to the end of the last one; what follows it is [`GzMembers::trailing`]
/// (flate2's `MultiGzDecoder` takes any bytes after a member for another
/// member and fails on them with "unexpected end of file").
struct GzMembers<'a> {
    member: flate2::bufread::GzDecoder<&'a [u8]>,
}

impl<'a> GzMembers<'a> {
    fn new(bytes: &'a [u8]) -> Self {
        GzMembers {
            member: flate2::bufread::GzDecoder::new(bytes),
        }
    }

    /// The bytes after the members (once read to the end).
    fn trailing(&self) -> &'a [u8] {
        self.member.get_ref()
    }
}

impl Read for GzMembers<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        loop {
            let n = self.member.read(buf)?;
            let rest = self.trailing();
            // The member ended and another one starts (the gzip magic): go on into it.
            if n == 0 && !buf.is_empty() && rest.starts_with(&[0x1f, 0x8b]) {
                self.member = flate2::bufread::GzDecoder::new(rest);
                continue;
            }
            return Ok(n);
        }
    }
}

/// Bytes after the gzip stream: zero padding (some transfer tools append
/// it; `gzip -d` ignores it too) is accepted with a warning (returned),
/// anything else refused, as the file is then damaged or not what its name says.
fn check_trailing(path: &Path, trailing: &[u8]) -> Result<Option<String>, NiftiError> {
    if trailing.is_empty() {
        Ok(None)
    } else if trailing.iter().all(|&b| b == 0) {
        Ok(Some(warned(format!(
            "{}: {} zero byte(s) of padding after the gzip stream ignored",
            path.display(),
            trailing.len()
        ))))
    } else {
        Err(invalid(
            path,
            format!(
                "{} trailing byte(s) after the gzip stream that are neither zero padding \
                 nor another gzip member: the file is damaged (or two files were joined)",
                trailing.len()
            ),
        ))
    }
}

/// The data must hold every voxel the header declares (all volumes); more
/// is warned about (two files joined read as one, the second one lost): the
/// warning is returned.
fn check_size(path: &Path, layout: &Layout, total: u64) -> Result<Option<String>, NiftiError> {
    if total > layout.file_end() {
        return Ok(Some(warned(format!(
            "{}: {} byte(s) after the data the header declares are ignored (two files joined?)",
            path.display(),
            total - layout.file_end()
        ))));
    }
    if total < layout.file_end() {
        return Err(invalid(
            path,
            format!(
                "data size does not match the header: it declares {}x{}x{} x {} volume(s) of {} byte(s) from offset {} ({} bytes), the data has {} bytes",
                layout.dims[0],
                layout.dims[1],
                layout.dims[2],
                layout.volumes,
                layout.voxel_type.size(),
                layout.offset,
                layout.file_end(),
                total
            ),
        ));
    }
    Ok(None)
}

/// Human name of a NIfTI datatype code (for error messages).
fn datatype_name(code: i16) -> &'static str {
    match code {
        0 => "unknown",
        1 => "binary (1 bit)",
        32 => "complex64",
        128 => "RGB24",
        1024 => "int64",
        1280 => "uint64",
        1536 => "float128",
        1792 => "complex128",
        2048 => "complex256",
        2304 => "RGBA32",
        _ => "unrecognised",
    }
}

struct Layout {
    header: nifti::NiftiHeader,
    dims: [usize; 3],
    volumes: u64,
    voxel_type: VoxelType,
    offset: u64,
    /// What reading the header warned about (for [`Image::warnings`]).
    warnings: Vec<String>,
}

impl Layout {
    fn n3(&self) -> u64 {
        self.dims.iter().map(|&d| d as u64).product()
    }
    /// End of the first volume's bytes.
    fn data_end(&self) -> u64 {
        self.offset + self.n3() * self.voxel_type.size() as u64
    }
    /// End of all volumes' bytes, as the header declares (n <= 2^31 checked, no overflow).
    fn file_end(&self) -> u64 {
        self.offset + self.n3() * self.volumes * self.voxel_type.size() as u64
    }
}

/// Why a header is refused as NIfTI-2 (it starts with sizeof_hdr = 540 in
/// either byte order; the nifti crate would only say "invalid NIfTI-1 file").
pub(crate) fn nifti2(header: &[u8]) -> Option<&'static str> {
    let first: [u8; 4] = header.get(..4)?.try_into().ok()?;
    (i32::from_le_bytes(first) == 540 || i32::from_be_bytes(first) == 540).then_some(
        "a NIfTI-2 file (sizeof_hdr 540): only NIfTI-1 is read; save it as NIfTI-1 \
         (e.g. nibabel's Nifti1Image)",
    )
}

/// dim[0] ..= dim[dim[0]] as the header stores them (i16, in the byte order
/// in which sizeof_hdr reads 348), checked: dim[0] in 1..7, every used
/// dim >= 1; the unused ones are 1. The nifti crate reads dims as u16 (a
/// dim of -5 became 65531) and guesses the byte order from dim[0] (dim[0] =
/// 8 read as a byte-swapped header with a nonsense sizeof_hdr). `header`
/// holds at least the first 56 bytes; `path` names the file (see [`no_header`]).
pub(crate) fn checked_dims(path: &Path, header: &[u8]) -> Result<[usize; 8], String> {
    let word = |at: usize| [header[at], header[at + 1], header[at + 2], header[at + 3]];
    let little = match (i32::from_le_bytes(word(0)), i32::from_be_bytes(word(0))) {
        (348, _) => true,
        (_, 348) => false,
        (le, _) => {
            return Err(no_header(
                path,
                format!("sizeof_hdr is {le}, not 348: not a NIfTI-1 header (NIfTI-2 is not read)"),
            ))
        }
    };
    let dim = |a: usize| {
        let b = [header[40 + 2 * a], header[41 + 2 * a]];
        if little {
            i16::from_le_bytes(b)
        } else {
            i16::from_be_bytes(b)
        }
    };
    let nd = dim(0);
    if !(1..=7).contains(&nd) {
        return Err(format!("dim[0] = {nd} is not in 1..7"));
    }
    let mut dims = [1usize; 8];
    dims[0] = nd as usize;
    for (a, d) in dims.iter_mut().enumerate().take(nd as usize + 1).skip(1) {
        match dim(a) {
            v if v >= 1 => *d = v as usize,
            v => {
                return Err(format!(
                    "dim[{a}] is {v}: a used dimension must be at least 1"
                ))
            }
        }
    }
    Ok(dims)
}

/// The number of volumes, dim[4], of a header's checked `dim`
/// ([`checked_dims`]): a dim beyond the 4th above 1 is refused, since
/// NIfTI's dim[5..7] hold several values per voxel, not time (a 5D file's
/// dim[5] was streamed as frames).
pub(crate) fn volume_count(dim: &[usize; 8]) -> Result<usize, String> {
    match (5..8).find(|&a| dim[a] > 1) {
        Some(a) => Err(format!(
            "dim[{a}] = {}: several values per voxel (NIfTI's dim[5..7]: vectors, tensors), \
             not a mask",
            dim[a]
        )),
        None => Ok(dim[4]),
    }
}

fn parse_header(path: &Path, bytes: &[u8]) -> Result<Layout, NiftiError> {
    if bytes.len() < 348 {
        return Err(invalid(
            path,
            no_header(
                path,
                format!("truncated header ({} bytes, need 348)", bytes.len()),
            ),
        ));
    }
    if let Some(why) = nifti2(bytes) {
        return Err(invalid(path, why));
    }
    let dim = checked_dims(path, bytes).map_err(|e| invalid(path, e))?;
    let header = nifti::NiftiHeader::from_reader(&bytes[..348])
        .map_err(|e| invalid(path, format!("not a NIfTI-1 header: {e}")))?;
    let dims = [dim[1], dim[2], dim[3]];
    let volumes = volume_count(&dim).map_err(|e| invalid(path, e))? as u64;
    // dims are <= 32767: the 3D product fits in u64; with the volumes it may saturate.
    let n: u64 = dims
        .iter()
        .map(|&d| d as u64)
        .product::<u64>()
        .saturating_mul(volumes);
    if n > MAX_VOXELS {
        return Err(invalid(
            path,
            format!("declares {n} voxels, over the limit of 2^31"),
        ));
    }
    let voxel_type = VoxelType::from_code(header.datatype).ok_or_else(|| {
        invalid(
            path,
            format!(
                "unsupported datatype {} (code {}); supported: u8, i8, u16, i16, u32, i32, f32, f64",
                datatype_name(header.datatype),
                header.datatype
            ),
        )
    })?;
    if &header.magic != b"n+1\0" {
        return Err(invalid(
            path,
            "two-file NIfTI (.hdr/.img, magic \"ni1\") is not supported; convert to single-file .nii",
        ));
    }
    let mut warnings = Vec::new();
    // vox_offset below the header means "right after the header" in sloppy writers.
    let offset = if header.vox_offset.is_finite() && header.vox_offset >= 348.0 {
        if header.vox_offset > 1e9 {
            return Err(invalid(
                path,
                format!("vox_offset {} is implausibly large", header.vox_offset),
            ));
        }
        header.vox_offset as u64
    } else {
        // NaN and infinity are not "before the header": say what they are.
        let what = if header.vox_offset.is_finite() {
            "is before the end of the header"
        } else {
            "is not a byte offset"
        };
        warnings.push(warned(format!(
            "{}: vox_offset {} {what}; reading the data from byte 352",
            path.display(),
            header.vox_offset
        )));
        352
    };
    Ok(Layout {
        header,
        dims,
        volumes,
        voxel_type,
        offset,
        warnings,
    })
}

fn decode(
    path: &Path,
    bytes: &[u8],
    mut layout: Layout,
    warnings: Vec<String>,
) -> Result<Image, NiftiError> {
    if (bytes.len() as u64) < layout.data_end() {
        return Err(invalid(path, "data size does not match the header"));
    }
    let h = &layout.header;
    let little = h.endianness == nifti::Endianness::Little;
    let raw = &bytes[layout.offset as usize..layout.data_end() as usize];
    let (slope, inter) = if h.scl_slope.is_finite() && h.scl_slope != 0.0 {
        (
            h.scl_slope as f64,
            if h.scl_inter.is_finite() {
                h.scl_inter as f64
            } else {
                0.0
            },
        )
    } else {
        (1.0, 0.0)
    };
    let size = layout.voxel_type.size();
    let mut values = Vec::with_capacity(layout.n3() as usize);
    for chunk in raw.chunks_exact(size) {
        let mut b = [0u8; 8];
        b[..size].copy_from_slice(chunk);
        if !little {
            b[..size].reverse();
        }
        let v = match layout.voxel_type {
            VoxelType::U8 => b[0] as f64,
            VoxelType::I8 => b[0] as i8 as f64,
            VoxelType::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            VoxelType::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            VoxelType::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            VoxelType::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            VoxelType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            VoxelType::F64 => f64::from_le_bytes(b),
        };
        values.push(v * slope + inter);
    }
    let [nx, ny, nz] = layout.dims;
    // NIfTI stores x fastest: that is Fortran order for an [i, j, k] array.
    let data = ndarray::Array3::from_shape_vec(ndarray::ShapeBuilder::f((nx, ny, nz)), values)
        .map_err(|e| invalid(path, format!("internal shape error: {e}")))?;
    // The header's warnings first, in the order they were logged.
    let mut warnings = [std::mem::take(&mut layout.warnings), warnings].concat();
    let affine = header_affine(path, h, &mut warnings)?;
    let pixdim = [1, 2, 3].map(|a| h.pixdim[a] as f64);
    let other_qform =
        (h.sform_code > 0 && h.qform_code > 0 && pixdim.iter().all(|p| p.is_finite() && *p > 0.0))
            .then(|| qform_affine(h, pixdim))
            .filter(|q| {
                // Within f32 rounding of the sform it is the same place.
                let apart = (q - affine).iter().fold(0.0f64, |m, v| m.max(v.abs()));
                check_affine(q).is_ok() && apart > 1e-5 * (1.0 + affine.abs().max())
            });
    Ok(Image {
        volume: Volume {
            grid: Grid {
                dims: layout.dims,
                affine,
            },
            data,
        },
        voxel_type: layout.voxel_type,
        scaled: slope != 1.0 || inter != 0.0,
        volumes_in_file: layout.volumes as usize,
        space_codes: SpaceCodes {
            sform: h.sform_code,
            qform: h.qform_code,
        },
        other_qform,
        warnings,
    })
}

/// Voxel -> world affine: sform if set, else qform, else pixdim scaling.
/// A pixdim that is no voxel size is read as 1 mm with a warning in
/// `warnings` (it was read so without a word).
fn header_affine(
    path: &Path,
    h: &nifti::NiftiHeader,
    warnings: &mut Vec<String>,
) -> Result<Matrix4<f64>, NiftiError> {
    let mut pix = |a: usize| {
        let p = h.pixdim[a];
        if p.is_finite() && p > 0.0 {
            p as f64
        } else {
            warnings.push(warned(format!(
                "{}: pixdim[{a}] = {p} is not a voxel size (and there is no sform): read as 1 mm",
                path.display()
            )));
            1.0
        }
    };
    let m = if h.sform_code > 0 {
        let r = [h.srow_x, h.srow_y, h.srow_z];
        let mut m = Matrix4::identity();
        for (i, row) in r.iter().enumerate() {
            for j in 0..4 {
                m[(i, j)] = row[j] as f64;
            }
        }
        m
    } else if h.qform_code > 0 {
        qform_affine(h, [pix(1), pix(2), pix(3)])
    } else {
        let mut m = Matrix4::identity();
        for a in 0..3 {
            m[(a, a)] = pix(a + 1);
        }
        m
    };
    check_affine(&m).map_err(|why| invalid(path, why))?;
    Ok(m)
}

/// The qform's voxel -> world affine: quaternion, the voxel sizes `pixdim`
/// (pixdim[1..=3]) with qfac, offset.
fn qform_affine(h: &nifti::NiftiHeader, pixdim: [f64; 3]) -> Matrix4<f64> {
    let (b, c, d) = (h.quatern_b as f64, h.quatern_c as f64, h.quatern_d as f64);
    let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
    let rot = UnitQuaternion::from_quaternion(Quaternion::new(a, b, c, d)).to_rotation_matrix();
    let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
    let mut m = Matrix4::identity();
    let scale = [pixdim[0], pixdim[1], pixdim[2] * qfac];
    for i in 0..3 {
        for j in 0..3 {
            m[(i, j)] = rot[(i, j)] * scale[j];
        }
    }
    m[(0, 3)] = h.quatern_x as f64;
    m[(1, 3)] = h.quatern_y as f64;
    m[(2, 3)] = h.quatern_z as f64;
    m
}

/// Smallest voxel volume accepted, mm^3 (a 1e-4 mm cube): below it the
/// world <-> index maps lose their precision; MRI voxels are >= 1e-3 mm^3.
pub const MIN_VOXEL_MM3: f64 = 1e-12;

/// Why a header's voxel-to-world affine is unusable: not finite, singular
/// (a zero or repeated axis), or voxels too small (often a unit slip).
fn check_affine(m: &Matrix4<f64>) -> Result<(), String> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err("the voxel-to-world affine is not finite (NaN or infinite entries)".into());
    }
    let lin = m.fixed_view::<3, 3>(0, 0);
    let sizes: Vec<f64> = (0..3).map(|a| lin.column(a).norm()).collect();
    let volume = lin.determinant().abs();
    if volume >= MIN_VOXEL_MM3 {
        return Ok(());
    }
    // |det| / the product of the column lengths is |sin| of the axes' spread:
    // 0 for parallel or zero axes, 1 for orthogonal ones.
    let spread = volume / sizes.iter().product::<f64>();
    if !(spread > 1e-6) {
        return Err(format!(
            "the voxel-to-world affine is singular (voxel axes of lengths {:.3e}, {:.3e}, \
             {:.3e} mm are zero or parallel)",
            sizes[0], sizes[1], sizes[2]
        ));
    }
    Err(format!(
        "the voxel spacing {:.3e} x {:.3e} x {:.3e} mm is too small (a voxel must hold at \
         least {MIN_VOXEL_MM3:e} mm^3): check the units of the header's spacing",
        sizes[0], sizes[1], sizes[2]
    ))
}

/// Scalars that can be written as NIfTI voxels.
pub trait NiftiScalar: Copy {
    /// On-disk type.
    const TYPE: VoxelType;
    /// Little-endian bytes of the value.
    fn write_le(self, out: &mut Vec<u8>);
}

macro_rules! nifti_scalar {
    ($t:ty, $v:expr) => {
        impl NiftiScalar for $t {
            const TYPE: VoxelType = $v;
            fn write_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
        }
    };
}
nifti_scalar!(u8, VoxelType::U8);
nifti_scalar!(i8, VoxelType::I8);
nifti_scalar!(u16, VoxelType::U16);
nifti_scalar!(i16, VoxelType::I16);
nifti_scalar!(u32, VoxelType::U32);
nifti_scalar!(i32, VoxelType::I32);
nifti_scalar!(f32, VoxelType::F32);
nifti_scalar!(f64, VoxelType::F64);

/// Writes a volume as a single-file NIfTI-1 (`.nii`, or gzip-compressed when the
/// name ends in `.gz`), its grid affine as sform and qform, both "aligned"
/// (see [`write_volume_coded`]).
pub fn write_volume<T: NiftiScalar>(path: &Path, volume: &Volume<T>) -> Result<(), NiftiError> {
    write_volume_coded(path, volume, SpaceCodes::ALIGNED, None)
}

/// As [`write_volume`], declaring the frame with `codes`: see [`encode_volume_coded`].
pub fn write_volume_coded<T: NiftiScalar>(
    path: &Path,
    volume: &Volume<T>,
    codes: SpaceCodes,
    qform: Option<&Matrix4<f64>>,
) -> Result<(), NiftiError> {
    let bytes = encode_volume_coded(volume, codes, qform);
    let file = std::fs::File::create(path).map_err(|e| io_err(path, e))?;
    let mut w = std::io::BufWriter::new(file);
    if is_gz(path) {
        let mut enc = flate2::write::GzEncoder::new(w, flate2::Compression::fast());
        enc.write_all(&bytes).map_err(|e| io_err(path, e))?;
        enc.finish()
            .map_err(|e| io_err(path, e))?
            .flush()
            .map_err(|e| io_err(path, e))?;
    } else {
        w.write_all(&bytes).map_err(|e| io_err(path, e))?;
        w.flush().map_err(|e| io_err(path, e))?;
    }
    Ok(())
}

/// The bytes of an uncompressed single-file NIfTI-1 image of `volume`, its
/// sform and qform "aligned" ([`SpaceCodes::ALIGNED`]).
pub fn encode_volume<T: NiftiScalar>(volume: &Volume<T>) -> Vec<u8> {
    encode_volume_coded(volume, SpaceCodes::ALIGNED, None)
}

/// Largest |cosine| between two grid axes for which a qform is written: a
/// qform cannot hold shear, and below this it is only f32 rounding.
pub const MAX_QFORM_SHEAR: f64 = 1e-6;

/// The qform of an affine without shear (its axes' lengths `spacing`):
/// quaternion (b, c, d), qfac and the offset.
fn qform_of(affine: &Matrix4<f64>, spacing: [f64; 3]) -> ([f64; 3], f64, [f64; 3]) {
    let lin: Matrix3<f64> = affine.fixed_view::<3, 3>(0, 0).into_owned();
    let mut rot = lin * Matrix3::from_diagonal(&Vector3::from(spacing.map(|s| 1.0 / s)));
    // NIfTI: R diag(pixdim1, pixdim2, qfac pixdim3) with R a proper rotation.
    let qfac = if rot.determinant() < 0.0 { -1.0 } else { 1.0 };
    rot.column_mut(2).scale_mut(qfac);
    // Shepperd's closed form (branches on the largest diagonal term):
    // nalgebra's iterative `from_matrix` starts at the identity and, for a
    // half turn such as LAS's diag(-1, 1, -1), stalled at it (a qform with
    // x and z flipped, 209 mm off at the far corner).
    let q = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(rot));
    // The header stores b, c, d; a = sqrt(1 - b² - c² - d²) must be >= 0.
    let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
    let quat = [q.i * sign, q.j * sign, q.k * sign];
    (quat, qfac, [affine[(0, 3)], affine[(1, 3)], affine[(2, 3)]])
}

/// The bytes of an uncompressed single-file NIfTI-1 image of `volume`: the
/// grid affine as sform with `codes.sform`, and as qform with `codes.qform`
/// when its axes are orthogonal (|cos| <= [`MAX_QFORM_SHEAR`]; otherwise
/// qform_code 0, as a qform cannot hold shear).
///
/// `qform` (an affine without shear), when given, is written as the qform
/// instead of the grid's affine: the placement that a reader preferring the
/// qform gives the image this one derives from ([`Image::qform_of`]).
pub fn encode_volume_coded<T: NiftiScalar>(
    volume: &Volume<T>,
    codes: SpaceCodes,
    qform: Option<&Matrix4<f64>>,
) -> Vec<u8> {
    let g = &volume.grid;
    let sp = g.spacing();
    let mut h = vec![0u8; 352];
    let put_i16 =
        |h: &mut Vec<u8>, at: usize, v: i16| h[at..at + 2].copy_from_slice(&v.to_le_bytes());
    let put_f32 =
        |h: &mut Vec<u8>, at: usize, v: f32| h[at..at + 4].copy_from_slice(&v.to_le_bytes());
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    put_i16(&mut h, 40, 3);
    for a in 0..3 {
        put_i16(&mut h, 42 + 2 * a, g.dims[a] as i16);
    }
    for a in 3..7 {
        put_i16(&mut h, 42 + 2 * a, 1);
    }
    put_i16(&mut h, 70, T::TYPE.code());
    put_i16(&mut h, 72, (T::TYPE.size() * 8) as i16);
    let qform = match qform {
        Some(q) => {
            let sizes = [0, 1, 2].map(|a| q.fixed_view::<3, 1>(0, a).norm());
            Some(qform_of(q, sizes))
        }
        None => (g.shear() <= MAX_QFORM_SHEAR).then(|| qform_of(&g.affine, sp)),
    };
    put_f32(&mut h, 76, qform.map_or(1.0, |q| q.1) as f32); // pixdim[0] = qfac
    for a in 0..3 {
        put_f32(&mut h, 80 + 4 * a, sp[a] as f32);
    }
    put_f32(&mut h, 108, 352.0); // vox_offset
    put_f32(&mut h, 112, 1.0); // scl_slope
    h[123] = 2; // xyzt_units: mm
    put_i16(&mut h, 254, codes.sform);
    if let Some((quat, _, offset)) = qform {
        put_i16(&mut h, 252, codes.qform);
        for a in 0..3 {
            put_f32(&mut h, 256 + 4 * a, quat[a] as f32);
            put_f32(&mut h, 268 + 4 * a, offset[a] as f32);
        }
    }
    for r in 0..3 {
        for c in 0..4 {
            put_f32(&mut h, 280 + 16 * r + 4 * c, g.affine[(r, c)] as f32);
        }
    }
    h[344..348].copy_from_slice(b"n+1\0");
    h.reserve(g.len() * T::TYPE.size());
    // x fastest on disk.
    for k in 0..g.dims[2] {
        for j in 0..g.dims[1] {
            for i in 0..g.dims[0] {
                volume.data[[i, j, k]].write_le(&mut h);
            }
        }
    }
    h
}

/// World position of the centre of voxel `ijk` (helper for tests and callers).
pub fn voxel_centre(grid: &Grid, ijk: [usize; 3]) -> Vec3 {
    grid.to_world(Vec3::new(ijk[0] as f64, ijk[1] as f64, ijk[2] as f64))
}
