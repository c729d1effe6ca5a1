//! Message contents (big-endian), as `Documents/Protocol/*.md` and `igtl_*.h` of the
//! reference library lay them out.
//!
//! - TRANSFORM: 12 × f32, the upper 3×4 of the 4×4 matrix column by column (`R11 R21 R31
//!   R12 … TX TY TZ`), translation in mm. The matrix maps the device name's `A` to `B`
//!   (PLUS's `AToB`).
//! - STATUS: code u16, sub-code i64, error name char[20], then the message (the reference
//!   library writes it NUL-terminated; so do we).
//! - STRING: encoding u16 (IANA MIBenum, 3 = US-ASCII, 106 = UTF-8), length u16, the bytes.
//! - POINT: N × 136 bytes: name char[64], group char[32], RGBA u8[4], XYZ f32[3] (mm),
//!   diameter f32, owner char[20].
//! - IMAGE: a 72-byte image header (version, components, scalar type, endianness, RAS/LPS,
//!   size u16[3], matrix f32[12], sub-volume offset and size u16[3]) and the pixels.
//! - COMMAND and RTS_COMMAND: id u32, name char[32], encoding u16, length u32, the text.
//! - Queries: `GET_`, `STT_`, `STP_` and the reply `RTS_`, followed by a type name the
//!   12-byte field may shorten (`GET_TRANS` for TRANSFORM); bodies are type-specific
//!   (mostly empty; an `RTS_` a u8 status) and kept as bytes.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};

use crate::error::EncodeError;
use crate::header::{get_name, put_name};

/// A body field that could not be read: which, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct BodyFault {
    pub field: &'static str,
    pub problem: String,
}

impl BodyFault {
    fn new(field: &'static str, problem: impl Into<String>) -> Self {
        Self {
            field,
            problem: problem.into(),
        }
    }
}

/// Bounds-checked big-endian reads over a body.
pub(crate) struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, at: 0 }
    }

    pub fn remaining(&self) -> usize {
        self.bytes.len() - self.at
    }

    pub fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], BodyFault> {
        if n > self.remaining() {
            return Err(BodyFault::new(
                field,
                format!(
                    "needs {n} bytes at offset {}, the body has {} left",
                    self.at,
                    self.remaining()
                ),
            ));
        }
        let out = &self.bytes[self.at..self.at + n];
        self.at += n;
        Ok(out)
    }

    fn array<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], BodyFault> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, field)?);
        Ok(out)
    }

    pub fn u8(&mut self, field: &'static str) -> Result<u8, BodyFault> {
        Ok(self.array::<1>(field)?[0])
    }
    pub fn u16(&mut self, field: &'static str) -> Result<u16, BodyFault> {
        Ok(u16::from_be_bytes(self.array(field)?))
    }
    pub fn u32(&mut self, field: &'static str) -> Result<u32, BodyFault> {
        Ok(u32::from_be_bytes(self.array(field)?))
    }
    pub fn i64(&mut self, field: &'static str) -> Result<i64, BodyFault> {
        Ok(i64::from_be_bytes(self.array(field)?))
    }
    pub fn f32(&mut self, field: &'static str) -> Result<f32, BodyFault> {
        Ok(f32::from_be_bytes(self.array(field)?))
    }
    pub fn rest(&mut self) -> &'a [u8] {
        let out = &self.bytes[self.at..];
        self.at = self.bytes.len();
        out
    }
}

fn name_field(
    out: &mut Vec<u8>,
    size: usize,
    what: &'static str,
    value: &str,
) -> Result<(), EncodeError> {
    let start = out.len();
    out.resize(start + size, 0);
    put_name(&mut out[start..], what, value)
}

/// A rigid (or, from a peer, any affine) 3×4 transform, `b_from_a` for device name `AToB`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    /// The upper three rows of the 4×4 matrix; translation (column 3) in mm.
    pub rows: [[f32; 4]; 3],
}

/// A TRANSFORM whose 3×3 part is not a rotation (Slicer transforms may scale or shear).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error(
    "not a rigid transform: |RᵀR − I| reaches {orthonormality_error:.2e} (tolerance {tolerance:.0e}), det R = {determinant:.4}"
)]
pub struct NotRigid {
    pub orthonormality_error: f64,
    pub determinant: f64,
    pub tolerance: f64,
}

impl Transform {
    pub const IDENTITY: Self = Self {
        rows: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ],
    };

    /// From a rigid transform in mm (rounded to f32, the wire's precision).
    pub fn from_isometry(b_from_a: &Isometry3<f64>) -> Self {
        let m = b_from_a.to_homogeneous();
        let mut rows = [[0f32; 4]; 3];
        for (r, row) in rows.iter_mut().enumerate() {
            for (c, value) in row.iter_mut().enumerate() {
                *value = m[(r, c)] as f32;
            }
        }
        Self { rows }
    }

    /// The full 4×4 matrix.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        for (r, row) in self.rows.iter().enumerate() {
            for (c, value) in row.iter().enumerate() {
                m[(r, c)] = f64::from(*value);
            }
        }
        m
    }

    /// The rigid transform, when the 3×3 part is a rotation within `tolerance` (f32 on
    /// the wire carries about 1e-7; a peer's rounding stays far below 1e-4).
    pub fn to_isometry(&self, tolerance: f64) -> Result<Isometry3<f64>, NotRigid> {
        let m = self.matrix();
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let orthonormality_error = (r.transpose() * r - Matrix3::identity()).abs().max();
        let determinant = r.determinant();
        if !(orthonormality_error <= tolerance && determinant > 0.0) {
            return Err(NotRigid {
                orthonormality_error,
                determinant,
                tolerance,
            });
        }
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
        Ok(Isometry3::from_parts(
            Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
            rotation,
        ))
    }

    pub(crate) fn write(&self, out: &mut Vec<u8>) {
        for c in 0..4 {
            for r in 0..3 {
                out.extend_from_slice(&self.rows[r][c].to_be_bytes());
            }
        }
    }

    pub(crate) fn read(body: &[u8]) -> Result<Self, BodyFault> {
        if body.len() != 48 {
            return Err(BodyFault::new(
                "matrix",
                format!("a TRANSFORM body is 48 bytes, this one {}", body.len()),
            ));
        }
        let mut reader = Reader::new(body);
        let mut rows = [[0f32; 4]; 3];
        for c in 0..4 {
            for row in &mut rows {
                row[c] = reader.f32("matrix")?;
            }
        }
        Ok(Self { rows })
    }
}

/// STATUS codes of the protocol (`igtl_status.h`).
pub mod status_code {
    pub const INVALID: u16 = 0;
    pub const OK: u16 = 1;
    pub const UNKNOWN_ERROR: u16 = 2;
    pub const NOT_FOUND: u16 = 4;
    pub const ACCESS_DENIED: u16 = 5;
    pub const CONFIG_ERROR: u16 = 10;
    pub const ILLEGAL_INSTRUCTION: u16 = 12;
    pub const NOT_READY: u16 = 13;
    pub const DISABLED: u16 = 15;
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    pub code: u16,
    pub sub_code: i64,
    /// At most 20 bytes.
    pub error_name: String,
    pub message: String,
}

impl Status {
    const FIXED: usize = 30;

    pub(crate) fn write(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        if self.message.as_bytes().contains(&0) {
            return Err(EncodeError::Nul {
                field: "status message",
                value: self.message.clone(),
            });
        }
        out.extend_from_slice(&self.code.to_be_bytes());
        out.extend_from_slice(&self.sub_code.to_be_bytes());
        name_field(out, 20, "status error name", &self.error_name)?;
        out.extend_from_slice(self.message.as_bytes());
        out.push(0);
        Ok(())
    }

    pub(crate) fn read(body: &[u8]) -> Result<Self, BodyFault> {
        let mut reader = Reader::new(body);
        if body.len() < Self::FIXED {
            return Err(BodyFault::new(
                "status",
                format!(
                    "a STATUS body has at least {} bytes, this one {}",
                    Self::FIXED,
                    body.len()
                ),
            ));
        }
        let code = reader.u16("code")?;
        let sub_code = reader.i64("sub-code")?;
        let error_name = get_name(reader.take(20, "error name")?);
        let message = get_name(reader.rest());
        Ok(Self {
            code,
            sub_code,
            error_name,
            message,
        })
    }
}

/// IANA MIBenum of US-ASCII, the protocol's default text encoding.
pub const ENCODING_US_ASCII: u16 = 3;
/// IANA MIBenum of UTF-8.
pub const ENCODING_UTF8: u16 = 106;

/// A STRING: text with its encoding. Text of another encoding than US-ASCII or UTF-8 is
/// read lossily as UTF-8.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Text {
    pub encoding: u16,
    pub text: String,
}

impl Text {
    pub fn utf8(text: impl Into<String>) -> Self {
        Self {
            encoding: ENCODING_UTF8,
            text: text.into(),
        }
    }

    pub(crate) fn write(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let bytes = self.text.as_bytes();
        let len = u16::try_from(bytes.len()).map_err(|_| EncodeError::TooLong {
            field: "string",
            value: self.text.chars().take(40).collect(),
            len: bytes.len(),
            max: usize::from(u16::MAX),
        })?;
        out.extend_from_slice(&self.encoding.to_be_bytes());
        out.extend_from_slice(&len.to_be_bytes());
        out.extend_from_slice(bytes);
        Ok(())
    }

    pub(crate) fn read(body: &[u8]) -> Result<Self, BodyFault> {
        let mut reader = Reader::new(body);
        let encoding = reader.u16("encoding")?;
        let len = reader.u16("length")?;
        let text = reader.take(usize::from(len), "string")?;
        Ok(Self {
            encoding,
            text: String::from_utf8_lossy(text).into_owned(),
        })
    }
}

/// A COMMAND (protocol v3; its reply is `RTS_COMMAND` with the same id and name): id u32,
/// name char[32], encoding u16, length u32, then the command, an XML element for PLUS
/// (`<Command Name="GetTransform" …/>`). `igtl_command.h`: `IGTL_COMMAND_HEADER_SIZE 42`
/// (its `IGTL_COMMAND_NAME_SIZE 128` is not the field's size; the struct's 32 is).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Command {
    pub command_id: u32,
    /// At most 32 bytes.
    pub name: String,
    pub encoding: u16,
    pub text: String,
}

impl Command {
    const NAME_SIZE: usize = 32;

    pub(crate) fn write(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let bytes = self.text.as_bytes();
        let len = u32::try_from(bytes.len()).map_err(|_| EncodeError::TooLong {
            field: "command",
            value: self.text.chars().take(40).collect(),
            len: bytes.len(),
            max: u32::MAX as usize,
        })?;
        out.extend_from_slice(&self.command_id.to_be_bytes());
        name_field(out, Self::NAME_SIZE, "command name", &self.name)?;
        out.extend_from_slice(&self.encoding.to_be_bytes());
        out.extend_from_slice(&len.to_be_bytes());
        out.extend_from_slice(bytes);
        Ok(())
    }

    pub(crate) fn read(body: &[u8]) -> Result<Self, BodyFault> {
        let mut reader = Reader::new(body);
        let command_id = reader.u32("command id")?;
        let name = get_name(reader.take(Self::NAME_SIZE, "command name")?);
        let encoding = reader.u16("command encoding")?;
        let len = reader.u32("command length")?;
        let text = reader.take(len as usize, "command")?;
        Ok(Self {
            command_id,
            name,
            encoding,
            text: String::from_utf8_lossy(text).into_owned(),
        })
    }
}

/// One element of a POINT list.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// At most 64 bytes.
    pub name: String,
    /// At most 32 bytes ("Landmark", "Fiducial", "Labeled Point"...).
    pub group: String,
    pub rgba: [u8; 4],
    pub position_mm: [f32; 3],
    pub diameter_mm: f32,
    /// At most 20 bytes: the device name of the image it belongs to.
    pub owner: String,
}

impl Point {
    pub const SIZE: usize = 136;

    pub(crate) fn write(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        name_field(out, 64, "point name", &self.name)?;
        name_field(out, 32, "point group", &self.group)?;
        out.extend_from_slice(&self.rgba);
        for v in self.position_mm {
            out.extend_from_slice(&v.to_be_bytes());
        }
        out.extend_from_slice(&self.diameter_mm.to_be_bytes());
        name_field(out, 20, "point owner", &self.owner)
    }

    pub(crate) fn read_list(body: &[u8]) -> Result<Vec<Self>, BodyFault> {
        if body.len() % Self::SIZE != 0 {
            return Err(BodyFault::new(
                "points",
                format!(
                    "{} bytes is not a whole number of {}-byte points",
                    body.len(),
                    Self::SIZE
                ),
            ));
        }
        let mut reader = Reader::new(body);
        let mut points = Vec::with_capacity(body.len() / Self::SIZE);
        while reader.remaining() > 0 {
            let name = get_name(reader.take(64, "point name")?);
            let group = get_name(reader.take(32, "point group")?);
            let mut rgba = [0u8; 4];
            rgba.copy_from_slice(reader.take(4, "point rgba")?);
            let position_mm = [
                reader.f32("point xyz")?,
                reader.f32("point xyz")?,
                reader.f32("point xyz")?,
            ];
            let diameter_mm = reader.f32("point diameter")?;
            let owner = get_name(reader.take(20, "point owner")?);
            points.push(Self {
                name,
                group,
                rgba,
                position_mm,
                diameter_mm,
                owner,
            });
        }
        Ok(points)
    }
}

/// Scalar types of an IMAGE (`igtl_image.h`).
pub mod scalar_type {
    pub const INT8: u8 = 2;
    pub const UINT8: u8 = 3;
    pub const INT16: u8 = 4;
    pub const UINT16: u8 = 5;
    pub const INT32: u8 = 6;
    pub const UINT32: u8 = 7;
    pub const FLOAT32: u8 = 10;
    pub const FLOAT64: u8 = 11;
}

/// Bytes per scalar of an IMAGE scalar type.
pub fn scalar_bytes(scalar_type: u8) -> Option<usize> {
    match scalar_type {
        2 | 3 => Some(1),
        4 | 5 => Some(2),
        6 | 7 | 10 => Some(4),
        11 => Some(8),
        _ => None,
    }
}

/// An IMAGE: a volume (a camera frame is `size = [w, h, 1]`) and its pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Components per pixel (1 grey, 3 RGB interleaved).
    pub components: u8,
    pub scalar_type: u8,
    /// Byte order of the pixels: 1 big-endian, 2 little-endian.
    pub endian: u8,
    /// 1 RAS, 2 LPS.
    pub coordinate: u8,
    pub size: [u16; 3],
    /// The i, j and k axes times their spacing, then the centre of the volume (mm).
    pub matrix: [f32; 12],
    pub subvolume_offset: [u16; 3],
    pub subvolume_size: [u16; 3],
    pub pixels: Vec<u8>,
}

impl Image {
    const HEADER: usize = 72;

    /// The pixel bytes the sub-volume needs, or why it has none.
    fn expected_pixel_bytes(&self) -> Result<usize, String> {
        let per_scalar = scalar_bytes(self.scalar_type)
            .ok_or_else(|| format!("scalar type {} is not defined", self.scalar_type))?;
        for axis in 0..3 {
            let end = u32::from(self.subvolume_offset[axis]) + u32::from(self.subvolume_size[axis]);
            if end > u32::from(self.size[axis]) {
                return Err(format!(
                    "sub-volume axis {axis} ends at {end}, past the image's {}",
                    self.size[axis]
                ));
            }
        }
        Ok(self
            .subvolume_size
            .iter()
            .map(|&s| usize::from(s))
            .product::<usize>()
            * usize::from(self.components)
            * per_scalar)
    }

    pub(crate) fn write(&self, out: &mut Vec<u8>, device_name: &str) -> Result<(), EncodeError> {
        let expected = self
            .expected_pixel_bytes()
            .map_err(|problem| EncodeError::Image {
                device_name: device_name.to_owned(),
                problem,
            })?;
        if expected != self.pixels.len() {
            return Err(EncodeError::Image {
                device_name: device_name.to_owned(),
                problem: format!(
                    "{} pixel bytes, the sub-volume needs {expected}",
                    self.pixels.len()
                ),
            });
        }
        out.extend_from_slice(&1u16.to_be_bytes());
        out.extend_from_slice(&[
            self.components,
            self.scalar_type,
            self.endian,
            self.coordinate,
        ]);
        for v in self.size {
            out.extend_from_slice(&v.to_be_bytes());
        }
        for v in self.matrix {
            out.extend_from_slice(&v.to_be_bytes());
        }
        for v in self.subvolume_offset.iter().chain(&self.subvolume_size) {
            out.extend_from_slice(&v.to_be_bytes());
        }
        out.extend_from_slice(&self.pixels);
        Ok(())
    }

    pub(crate) fn read(body: &[u8]) -> Result<Self, BodyFault> {
        if body.len() < Self::HEADER {
            return Err(BodyFault::new(
                "image header",
                format!("{} bytes, an IMAGE header has {}", body.len(), Self::HEADER),
            ));
        }
        let mut r = Reader::new(body);
        let version = r.u16("image header version")?;
        if version != 1 {
            return Err(BodyFault::new(
                "image header version",
                format!("{version}, only 1 is defined"),
            ));
        }
        let components = r.u8("components")?;
        let scalar_type = r.u8("scalar type")?;
        let endian = r.u8("endian")?;
        let coordinate = r.u8("coordinate")?;
        let size = [r.u16("size")?, r.u16("size")?, r.u16("size")?];
        let mut matrix = [0f32; 12];
        for v in &mut matrix {
            *v = r.f32("matrix")?;
        }
        let subvolume_offset = [
            r.u16("sub-volume offset")?,
            r.u16("sub-volume offset")?,
            r.u16("sub-volume offset")?,
        ];
        let subvolume_size = [
            r.u16("sub-volume size")?,
            r.u16("sub-volume size")?,
            r.u16("sub-volume size")?,
        ];
        let image = Self {
            components,
            scalar_type,
            endian,
            coordinate,
            size,
            matrix,
            subvolume_offset,
            subvolume_size,
            pixels: r.rest().to_vec(),
        };
        let expected = image
            .expected_pixel_bytes()
            .map_err(|problem| BodyFault::new("image header", problem))?;
        if expected != image.pixels.len() {
            return Err(BodyFault::new(
                "pixels",
                format!(
                    "{} bytes, the header's sub-volume needs {expected}",
                    image.pixels.len()
                ),
            ));
        }
        Ok(image)
    }
}

/// The four query forms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QueryKind {
    /// `GET_`: send one message of the type.
    Get,
    /// `STT_`: start streaming the type.
    Start,
    /// `STP_`: stop streaming it.
    Stop,
    /// `RTS_`: the reply to a query.
    Reply,
}

impl QueryKind {
    pub fn prefix(self) -> &'static str {
        match self {
            Self::Get => "GET_",
            Self::Start => "STT_",
            Self::Stop => "STP_",
            Self::Reply => "RTS_",
        }
    }

    pub(crate) fn parse(type_name: &str) -> Option<(Self, &str)> {
        [Self::Get, Self::Start, Self::Stop, Self::Reply]
            .into_iter()
            .find_map(|kind| {
                type_name
                    .strip_prefix(kind.prefix())
                    .map(|rest| (kind, rest))
            })
    }
}

/// The type a query's suffix names: the 12-byte field shortens some (`GET_TRANS`, and
/// `GET_TRANSFOR` in query.md's table) and they are read back to the full name.
pub fn queried_type(suffix: &str) -> &str {
    match suffix {
        "TRANS" | "TRANSFOR" | "TRANSFORM" => "TRANSFORM",
        other => other,
    }
}

/// The suffix the reference library writes for a type (`TRANSFORM` → `TRANS`).
pub fn query_suffix(type_name: &str) -> &str {
    match type_name {
        "TRANSFORM" => "TRANS",
        other => other,
    }
}
