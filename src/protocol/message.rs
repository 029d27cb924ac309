//! MRD (ISMRMRD) streaming message codec: a little-endian `u16` id, then the
//! payload of that id (see the "MR Data Message Format" of python-ismrmrd-server).
//!
//! Every length read from the stream is checked against [`Limits`] before it is
//! used, and payloads are read with `Read::take(..).read_to_end` into a buffer of
//! at most 64 MiB reserved up front that only grows as bytes actually arrive: a
//! client that announces 4 GiB and sends 10 bytes costs 64 MiB of address space
//! (untouched, so no resident memory) and 10 bytes.

use super::ProtocolError;
use std::io::{ErrorKind, Read, Write};

/// Id of a configuration file name (1024-byte null-terminated string).
pub const MRD_CONFIG_FILE: u16 = 1;
/// Id of configuration text (u32 length + text).
pub const MRD_CONFIG_TEXT: u16 = 2;
/// Id of the XML metadata header (u32 length + text).
pub const MRD_METADATA_XML_TEXT: u16 = 3;
/// Id of the end-of-stream message (no payload).
pub const MRD_CLOSE: u16 = 4;
/// Id of a log/info text (u32 length + text).
pub const MRD_TEXT: u16 = 5;
/// Id of a raw k-space acquisition (340-byte header + trajectory + data).
pub const MRD_ACQUISITION: u16 = 1008;
/// Id of an image (198-byte header + u64 attribute length + attributes + data).
pub const MRD_IMAGE: u16 = 1022;
/// Id of a waveform (40-byte header + u32 samples).
pub const MRD_WAVEFORM: u16 = 1026;

/// Size of the fixed [`ImageHeader`] on the wire.
pub const IMAGE_HEADER_BYTES: usize = 198;
/// Size of the fixed acquisition header (packed to 2 bytes).
pub const ACQUISITION_HEADER_BYTES: usize = 340;
/// Size of the fixed waveform header (natural alignment, unlike the others).
pub const WAVEFORM_HEADER_BYTES: usize = 40;
/// Size of the CONFIG_FILE payload.
pub const CONFIG_FILE_BYTES: usize = 1024;

/// Bounds applied to lengths read from the stream before anything is allocated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Largest CONFIG_TEXT / METADATA_XML_TEXT / TEXT payload, bytes.
    pub max_text_bytes: u64,
    /// Largest image attribute string, bytes.
    pub max_attribute_bytes: u64,
    /// Largest voxel count x channels of an image (and samples of a skipped message).
    pub max_voxels: u64,
}

impl Default for Limits {
    /// 16 MiB of text or attributes, 2^28 voxels (a 645^3 volume; 1 GiB as f32).
    fn default() -> Self {
        Limits {
            max_text_bytes: 16 << 20,
            max_attribute_bytes: 16 << 20,
            max_voxels: 1 << 28,
        }
    }
}

/// MRD sample types (`MRD_DataTypes`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataType {
    /// uint16
    UShort = 1,
    /// int16
    Short = 2,
    /// uint32
    UInt = 3,
    /// int32
    Int = 4,
    /// float32
    Float = 5,
    /// float64
    Double = 6,
    /// complex float32 (re, im)
    CxFloat = 7,
    /// complex float64 (re, im)
    CxDouble = 8,
}

impl DataType {
    /// The type of an MRD `data_type` code, if it is one.
    pub fn from_code(code: u16) -> Option<Self> {
        Some(match code {
            1 => DataType::UShort,
            2 => DataType::Short,
            3 => DataType::UInt,
            4 => DataType::Int,
            5 => DataType::Float,
            6 => DataType::Double,
            7 => DataType::CxFloat,
            8 => DataType::CxDouble,
            _ => return None,
        })
    }

    /// The MRD code.
    pub fn code(self) -> u16 {
        self as u16
    }

    /// Bytes per sample.
    pub fn sample_bytes(self) -> usize {
        match self {
            DataType::UShort | DataType::Short => 2,
            DataType::UInt | DataType::Int | DataType::Float => 4,
            DataType::Double | DataType::CxFloat => 8,
            DataType::CxDouble => 16,
        }
    }

    /// True for the complex types.
    pub fn is_complex(self) -> bool {
        matches!(self, DataType::CxFloat | DataType::CxDouble)
    }
}

/// The fixed 198-byte MRD image header (ISMRMRD `ImageHeader`, packed, little-endian).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImageHeader {
    /// Major version (1).
    pub version: u16,
    /// [`DataType`] code of the samples.
    pub data_type: u16,
    /// Bit mask of image flags.
    pub flags: u64,
    /// Measurement id.
    pub measurement_uid: u32,
    /// Samples along x (readout), y (phase), z (slice); x fastest in the data.
    pub matrix_size: [u16; 3],
    /// Physical extent (mm) of the three dimensions.
    pub field_of_view: [f32; 3],
    /// Receiver channels (4th dimension of the data).
    pub channels: u16,
    /// Centre of the volume, LPS mm relative to isocentre.
    pub position: [f32; 3],
    /// Direction cosine of x (readout), LPS.
    pub read_dir: [f32; 3],
    /// Direction cosine of y (phase encoding), LPS.
    pub phase_dir: [f32; 3],
    /// Direction cosine of z (slice), LPS.
    pub slice_dir: [f32; 3],
    /// Table position, LPS mm.
    pub patient_table_position: [f32; 3],
    /// Average counter.
    pub average: u16,
    /// Slice counter.
    pub slice: u16,
    /// Contrast counter.
    pub contrast: u16,
    /// Cardiac/respiratory phase counter.
    pub phase: u16,
    /// Repetition counter.
    pub repetition: u16,
    /// Set counter.
    pub set: u16,
    /// Acquisition time, 2.5 ms ticks.
    pub acquisition_time_stamp: u32,
    /// Physiology time stamps, 2.5 ms ticks.
    pub physiology_time_stamp: [u32; 3],
    /// Magnitude, phase, real, imag, complex...
    pub image_type: u16,
    /// Image index.
    pub image_index: u16,
    /// Series index.
    pub image_series_index: u16,
    /// Free integers.
    pub user_int: [i32; 8],
    /// Free floats.
    pub user_float: [f32; 8],
    /// Length of the attribute string (informative; the wire length is the u64 that follows).
    pub attribute_string_len: u32,
}

/// Little-endian field reader over a fixed buffer (offsets advance in field order).
struct Fields<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Fields<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut b = [0u8; N];
        b.copy_from_slice(&self.bytes[self.at..self.at + N]);
        self.at += N;
        b
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn i32(&mut self) -> i32 {
        i32::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
    fn array<T: Copy + Default, const N: usize>(&mut self, f: fn(&mut Self) -> T) -> [T; N] {
        let mut out = [T::default(); N];
        for v in out.iter_mut() {
            *v = f(self);
        }
        out
    }
}

impl ImageHeader {
    /// Decodes the 198 header bytes.
    pub fn from_bytes(bytes: &[u8; IMAGE_HEADER_BYTES]) -> Self {
        let mut f = Fields { bytes, at: 0 };
        ImageHeader {
            version: f.u16(),
            data_type: f.u16(),
            flags: f.u64(),
            measurement_uid: f.u32(),
            matrix_size: f.array(Fields::u16),
            field_of_view: f.array(Fields::f32),
            channels: f.u16(),
            position: f.array(Fields::f32),
            read_dir: f.array(Fields::f32),
            phase_dir: f.array(Fields::f32),
            slice_dir: f.array(Fields::f32),
            patient_table_position: f.array(Fields::f32),
            average: f.u16(),
            slice: f.u16(),
            contrast: f.u16(),
            phase: f.u16(),
            repetition: f.u16(),
            set: f.u16(),
            acquisition_time_stamp: f.u32(),
            physiology_time_stamp: f.array(Fields::u32),
            image_type: f.u16(),
            image_index: f.u16(),
            image_series_index: f.u16(),
            user_int: f.array(Fields::i32),
            user_float: f.array(Fields::f32),
            attribute_string_len: f.u32(),
        }
    }

    /// Encodes the header as its 198 wire bytes.
    pub fn to_bytes(&self) -> [u8; IMAGE_HEADER_BYTES] {
        let mut v: Vec<u8> = Vec::with_capacity(IMAGE_HEADER_BYTES);
        let f32s = |v: &mut Vec<u8>, a: &[f32]| a.iter().for_each(|x| v.extend(x.to_le_bytes()));
        v.extend(self.version.to_le_bytes());
        v.extend(self.data_type.to_le_bytes());
        v.extend(self.flags.to_le_bytes());
        v.extend(self.measurement_uid.to_le_bytes());
        self.matrix_size
            .iter()
            .for_each(|x| v.extend(x.to_le_bytes()));
        f32s(&mut v, &self.field_of_view);
        v.extend(self.channels.to_le_bytes());
        for a in [
            &self.position,
            &self.read_dir,
            &self.phase_dir,
            &self.slice_dir,
            &self.patient_table_position,
        ] {
            f32s(&mut v, a);
        }
        for x in [
            self.average,
            self.slice,
            self.contrast,
            self.phase,
            self.repetition,
            self.set,
        ] {
            v.extend(x.to_le_bytes());
        }
        v.extend(self.acquisition_time_stamp.to_le_bytes());
        self.physiology_time_stamp
            .iter()
            .for_each(|x| v.extend(x.to_le_bytes()));
        for x in [self.image_type, self.image_index, self.image_series_index] {
            v.extend(x.to_le_bytes());
        }
        self.user_int.iter().for_each(|x| v.extend(x.to_le_bytes()));
        f32s(&mut v, &self.user_float);
        v.extend(self.attribute_string_len.to_le_bytes());
        let mut out = [0u8; IMAGE_HEADER_BYTES];
        out.copy_from_slice(&v);
        out
    }

    /// Voxels x channels announced by the header (u64: cannot overflow from u16 factors).
    pub fn sample_count(&self) -> u64 {
        self.matrix_size.iter().map(|&n| n as u64).product::<u64>() * self.channels as u64
    }
}

/// One MRD image: header, attribute text (XML meta attributes) and raw sample bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct MrdImage {
    /// Fixed header.
    pub header: ImageHeader,
    /// Attribute string (usually XML), possibly empty.
    pub attributes: String,
    /// `matrix_size[0] * [1] * [2] * channels` samples of `header.data_type`, x fastest.
    pub data: Vec<u8>,
}

/// A decoded MRD message.
// Messages are handled one at a time, so the inline image header costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// CONFIG_FILE: name of a server-side configuration.
    ConfigFile(String),
    /// CONFIG_TEXT: configuration contents.
    ConfigText(String),
    /// METADATA_XML_TEXT: the ISMRMRD XML header.
    MetadataXml(String),
    /// CLOSE: end of the stream.
    Close,
    /// TEXT: log/info text.
    Text(String),
    /// IMAGE.
    Image(MrdImage),
    /// ACQUISITION, skipped: its total payload size in bytes.
    Acquisition {
        /// Bytes after the id.
        bytes: u64,
    },
    /// WAVEFORM, skipped: its total payload size in bytes.
    Waveform {
        /// Bytes after the id.
        bytes: u64,
    },
}

fn read_err(e: std::io::Error, what: &str) -> ProtocolError {
    match e.kind() {
        ErrorKind::UnexpectedEof => ProtocolError::Truncated {
            what: what.to_string(),
        },
        ErrorKind::WouldBlock | ErrorKind::TimedOut => ProtocolError::Timeout {
            what: what.to_string(),
        },
        _ => ProtocolError::Io(e),
    }
}

fn read_array<const N: usize>(r: &mut impl Read, what: &str) -> Result<[u8; N], ProtocolError> {
    let mut b = [0u8; N];
    r.read_exact(&mut b).map_err(|e| read_err(e, what))?;
    Ok(b)
}

/// Up-front reservation of a payload buffer: typical frames arrive without
/// regrowth, while a client announcing a huge (but bounded) payload only costs
/// what it actually sends beyond this.
const RESERVE_BYTES: u64 = 64 << 20;

/// Reads exactly `n` bytes (already bounded by the caller); beyond
/// [`RESERVE_BYTES`] the buffer grows only as bytes arrive.
fn read_bounded(r: &mut impl Read, n: u64, what: &str) -> Result<Vec<u8>, ProtocolError> {
    let mut v = Vec::with_capacity(n.min(RESERVE_BYTES) as usize);
    let got = r
        .take(n)
        .read_to_end(&mut v)
        .map_err(|e| read_err(e, what))?;
    if (got as u64) < n {
        return Err(ProtocolError::Truncated {
            what: format!("{what}: {got} of {n} bytes before the connection closed"),
        });
    }
    Ok(v)
}

/// Reads and discards exactly `n` bytes.
fn skip(r: &mut impl Read, n: u64, what: &str) -> Result<(), ProtocolError> {
    let got = std::io::copy(&mut r.take(n), &mut std::io::sink()).map_err(|e| read_err(e, what))?;
    if got < n {
        return Err(ProtocolError::Truncated {
            what: format!("{what}: {got} of {n} bytes before the connection closed"),
        });
    }
    Ok(())
}

fn bounded(what: &str, len: u64, max: u64) -> Result<u64, ProtocolError> {
    if len > max {
        return Err(ProtocolError::TooLarge {
            what: what.to_string(),
            len,
            max,
        });
    }
    Ok(len)
}

fn utf8(bytes: Vec<u8>) -> String {
    String::from_utf8(bytes).unwrap_or_else(|e| String::from_utf8_lossy(e.as_bytes()).into_owned())
}

/// A length-prefixed text. python-ismrmrd-server's senders append a NUL
/// (the ismrmrd library's do not): the text ends at the first NUL.
fn read_text(r: &mut impl Read, what: &str, limits: &Limits) -> Result<String, ProtocolError> {
    let len = u32::from_le_bytes(read_array(r, what)?) as u64;
    let len = bounded(what, len, limits.max_text_bytes)?;
    let mut bytes = read_bounded(r, len, what)?;
    if let Some(end) = bytes.iter().position(|&b| b == 0) {
        bytes.truncate(end);
    }
    Ok(utf8(bytes))
}

/// Reads the next message. `Ok(None)` when the connection closed cleanly before
/// a new message id (no CLOSE was sent).
pub fn read_message(r: &mut impl Read, limits: &Limits) -> Result<Option<Message>, ProtocolError> {
    let mut id = [0u8; 2];
    let mut got = 0;
    while got < 2 {
        match r.read(&mut id[got..]) {
            Ok(0) if got == 0 => return Ok(None),
            Ok(0) => {
                return Err(ProtocolError::Truncated {
                    what: "message id".into(),
                })
            }
            Ok(n) => got += n,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(read_err(e, "message id")),
        }
    }
    let id = u16::from_le_bytes(id);
    Ok(Some(match id {
        MRD_CONFIG_FILE => {
            let b: [u8; CONFIG_FILE_BYTES] = read_array(r, "CONFIG_FILE name")?;
            let end = b.iter().position(|&c| c == 0).unwrap_or(CONFIG_FILE_BYTES);
            Message::ConfigFile(utf8(b[..end].to_vec()))
        }
        MRD_CONFIG_TEXT => Message::ConfigText(read_text(r, "CONFIG_TEXT", limits)?),
        MRD_METADATA_XML_TEXT => Message::MetadataXml(read_text(r, "METADATA_XML_TEXT", limits)?),
        MRD_CLOSE => Message::Close,
        MRD_TEXT => Message::Text(read_text(r, "TEXT", limits)?),
        MRD_IMAGE => Message::Image(read_image(r, limits)?),
        MRD_ACQUISITION => {
            let h: [u8; ACQUISITION_HEADER_BYTES] = read_array(r, "acquisition header")?;
            let u16_at = |at: usize| u16::from_le_bytes([h[at], h[at + 1]]) as u64;
            let (samples, channels, traj) = (u16_at(34), u16_at(38), u16_at(176));
            bounded(
                "acquisition samples",
                samples * (channels + traj),
                limits.max_voxels,
            )?;
            let data = samples * traj * 4 + samples * channels * 8;
            skip(r, data, "acquisition data")?;
            Message::Acquisition {
                bytes: ACQUISITION_HEADER_BYTES as u64 + data,
            }
        }
        MRD_WAVEFORM => {
            let h: [u8; WAVEFORM_HEADER_BYTES] = read_array(r, "waveform header")?;
            let u16_at = |at: usize| u16::from_le_bytes([h[at], h[at + 1]]) as u64;
            let (samples, channels) = (u16_at(28), u16_at(30));
            bounded("waveform samples", samples * channels, limits.max_voxels)?;
            let data = samples * channels * 4;
            skip(r, data, "waveform data")?;
            Message::Waveform {
                bytes: WAVEFORM_HEADER_BYTES as u64 + data,
            }
        }
        other => return Err(ProtocolError::UnknownMessage(other)),
    }))
}

fn read_image(r: &mut impl Read, limits: &Limits) -> Result<MrdImage, ProtocolError> {
    let hb: [u8; IMAGE_HEADER_BYTES] = read_array(r, "image header")?;
    let header = ImageHeader::from_bytes(&hb);
    let attr_len = u64::from_le_bytes(read_array(r, "image attribute length")?);
    bounded("image attributes", attr_len, limits.max_attribute_bytes)?;
    let attributes = utf8(read_bounded(r, attr_len, "image attributes")?);
    let dtype = DataType::from_code(header.data_type)
        .ok_or(ProtocolError::UnknownDataType(header.data_type))?;
    let samples = bounded(
        "image voxels x channels",
        header.sample_count(),
        limits.max_voxels,
    )?;
    let data = read_bounded(r, samples * dtype.sample_bytes() as u64, "image data")?;
    Ok(MrdImage {
        header,
        attributes,
        data,
    })
}

fn write_text_payload(w: &mut impl Write, id: u16, text: &str) -> std::io::Result<()> {
    let len = u32::try_from(text.len())
        .map_err(|_| std::io::Error::new(ErrorKind::InvalidInput, "text over 4 GiB"))?;
    w.write_all(&id.to_le_bytes())?;
    w.write_all(&len.to_le_bytes())?;
    w.write_all(text.as_bytes())
}

/// Writes one message (acquisitions and waveforms are not written: they are only skipped).
pub fn write_message(w: &mut impl Write, msg: &Message) -> std::io::Result<()> {
    match msg {
        Message::ConfigFile(name) => {
            let mut b = [0u8; CONFIG_FILE_BYTES];
            let n = name.len().min(CONFIG_FILE_BYTES - 1);
            b[..n].copy_from_slice(&name.as_bytes()[..n]);
            w.write_all(&MRD_CONFIG_FILE.to_le_bytes())?;
            w.write_all(&b)
        }
        Message::ConfigText(t) => write_text_payload(w, MRD_CONFIG_TEXT, t),
        Message::MetadataXml(t) => write_text_payload(w, MRD_METADATA_XML_TEXT, t),
        Message::Close => w.write_all(&MRD_CLOSE.to_le_bytes()),
        Message::Text(t) => write_text_payload(w, MRD_TEXT, t),
        Message::Image(img) => {
            w.write_all(&MRD_IMAGE.to_le_bytes())?;
            w.write_all(&img.header.to_bytes())?;
            w.write_all(&(img.attributes.len() as u64).to_le_bytes())?;
            w.write_all(img.attributes.as_bytes())?;
            w.write_all(&img.data)
        }
        Message::Acquisition { .. } | Message::Waveform { .. } => Err(std::io::Error::new(
            ErrorKind::InvalidInput,
            "acquisitions and waveforms are read-only here",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_header() -> ImageHeader {
        ImageHeader {
            version: 1,
            data_type: DataType::Float.code(),
            flags: 0x0102_0304_0506_0708,
            measurement_uid: 77,
            matrix_size: [3, 4, 5],
            field_of_view: [30.0, 40.0, 50.0],
            channels: 1,
            position: [1.5, -2.5, 3.5],
            read_dir: [1.0, 0.0, 0.0],
            phase_dir: [0.0, 1.0, 0.0],
            slice_dir: [0.0, 0.0, 1.0],
            patient_table_position: [0.0, 0.0, -100.0],
            average: 1,
            slice: 2,
            contrast: 3,
            phase: 4,
            repetition: 5,
            set: 6,
            acquisition_time_stamp: 123_456,
            physiology_time_stamp: [7, 8, 9],
            image_type: 1,
            image_index: 10,
            image_series_index: 11,
            user_int: [1, -2, 3, -4, 5, -6, 7, -8],
            user_float: [0.5; 8],
            attribute_string_len: 0,
        }
    }

    #[test]
    fn header_field_offsets_follow_the_ismrmrd_struct() {
        // Offsets computed from the packed ImageHeader field list (2+2+8+4+6+12+2 ...).
        let b = sample_header().to_bytes();
        let u16_at = |at: usize| u16::from_le_bytes([b[at], b[at + 1]]);
        let u32_at = |at: usize| u32::from_le_bytes(b[at..at + 4].try_into().unwrap());
        let f32_at = |at: usize| f32::from_le_bytes(b[at..at + 4].try_into().unwrap());
        assert_eq!(u16_at(0), 1);
        assert_eq!(u16_at(2), 5);
        assert_eq!(u32_at(12), 77);
        assert_eq!([u16_at(16), u16_at(18), u16_at(20)], [3, 4, 5]);
        assert_eq!(f32_at(22), 30.0);
        assert_eq!(u16_at(34), 1);
        assert_eq!(f32_at(36), 1.5);
        assert_eq!(f32_at(48), 1.0); // read_dir[0]
        assert_eq!(f32_at(64), 1.0); // phase_dir[1]
        assert_eq!(f32_at(80), 1.0); // slice_dir[2]
        assert_eq!(f32_at(92), -100.0);
        assert_eq!(u16_at(96), 1); // average
        assert_eq!(u16_at(106), 6); // set
        assert_eq!(u32_at(108), 123_456);
        assert_eq!(u32_at(112), 7);
        assert_eq!(u16_at(124), 1); // image_type
        assert_eq!(u16_at(128), 11);
        assert_eq!(u32_at(130) as i32, 1);
        assert_eq!(u32_at(158) as i32, -8);
        assert_eq!(f32_at(162), 0.5);
        assert_eq!(u32_at(194), 0);
        assert_eq!(ImageHeader::from_bytes(&b), sample_header());
    }

    #[test]
    fn every_message_round_trips() {
        let msgs = vec![
            Message::ConfigFile("organflow".into()),
            Message::ConfigText("[track]\nmax_iter = 3".into()),
            Message::MetadataXml("<ismrmrdHeader/>".into()),
            Message::Text("hello".into()),
            Message::Image(MrdImage {
                header: sample_header(),
                attributes: "<meta/>".into(),
                data: vec![0u8; 3 * 4 * 5 * 4],
            }),
            Message::Close,
        ];
        let mut bytes = Vec::new();
        for m in &msgs {
            write_message(&mut bytes, m).unwrap();
        }
        let mut r = bytes.as_slice();
        for m in &msgs {
            assert_eq!(
                read_message(&mut r, &Limits::default()).unwrap().as_ref(),
                Some(m)
            );
        }
        assert_eq!(read_message(&mut r, &Limits::default()).unwrap(), None);
    }

    #[test]
    fn nul_terminated_texts_end_at_the_nul() {
        // python-ismrmrd-server's senders count a trailing NUL in the length.
        for (id, text) in [
            (MRD_TEXT, "hello"),
            (MRD_METADATA_XML_TEXT, "<ismrmrdHeader/>"),
        ] {
            let mut b = id.to_le_bytes().to_vec();
            b.extend((text.len() as u32 + 1).to_le_bytes());
            b.extend(text.as_bytes());
            b.push(0);
            b.extend(MRD_CLOSE.to_le_bytes());
            let mut r = b.as_slice();
            let m = read_message(&mut r, &Limits::default()).unwrap().unwrap();
            let got = match m {
                Message::Text(t) | Message::MetadataXml(t) => t,
                other => panic!("{other:?}"),
            };
            assert_eq!(got, text);
            // The NUL was consumed with the text: the next message is intact.
            assert_eq!(
                read_message(&mut r, &Limits::default()).unwrap(),
                Some(Message::Close)
            );
        }
    }

    #[test]
    fn oversized_lengths_are_refused_before_reading() {
        let limits = Limits::default();
        let mut b = MRD_TEXT.to_le_bytes().to_vec();
        b.extend(u32::MAX.to_le_bytes());
        let e = read_message(&mut b.as_slice(), &limits).unwrap_err();
        assert!(e.to_string().contains("TEXT"), "{e}");
        let mut b = MRD_IMAGE.to_le_bytes().to_vec();
        b.extend(sample_header().to_bytes());
        b.extend((17u64 << 20).to_le_bytes());
        let e = read_message(&mut b.as_slice(), &limits).unwrap_err();
        assert!(matches!(e, ProtocolError::TooLarge { .. }), "{e}");
    }
}
