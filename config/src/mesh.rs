//! Triangle meshes of preoperative models: reading OBJ, STL (ASCII and binary) and PLY
//! (ASCII and binary), validating them, and converting between patient coordinate conventions.
//!
//! Internally every model lives in **image space, LPS, millimetres**: +x towards the patient's
//! Left, +y Posterior, +z Superior (the DICOM convention). Files written in RAS (3D Slicer's
//! convention: +x Right, +y Anterior) are converted on load by negating x and y. That map is a
//! rotation by 180° about z (determinant +1), so triangle winding and outward normals survive.
//!
//! Readers: `tobj` for OBJ (polygons triangulated), `stl_io` for STL (it detects ASCII vs
//! binary), `ply-rs-bw` for PLY (polygons fan-triangulated). Writers exist for tests and the
//! phantom generator: OBJ and binary little-endian PLY are written here, binary STL by `stl_io`,
//! so a round trip is checked against an independent reader.

use std::fmt;
use std::fs::File;
use std::io::{self, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use nalgebra::Point3;
use ply_rs_bw::ply::Property;

/// A patient coordinate convention for image-space coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Convention {
    /// +x Left, +y Posterior, +z Superior (DICOM, ITK). The internal convention.
    Lps,
    /// +x Right, +y Anterior, +z Superior (3D Slicer, NIfTI world).
    Ras,
}

impl Convention {
    /// Maps a point written in this convention to LPS. The map is its own inverse, so the same
    /// function converts LPS back to this convention.
    pub fn to_lps(self, point: Point3<f64>) -> Point3<f64> {
        match self {
            Convention::Lps => point,
            Convention::Ras => Point3::new(-point.x, -point.y, point.z),
        }
    }

    /// Maps an LPS point into this convention.
    pub fn from_lps(self, point_lps: Point3<f64>) -> Point3<f64> {
        self.to_lps(point_lps)
    }

    /// The name used in configuration files: `"LPS"` or `"RAS"`.
    pub fn name(self) -> &'static str {
        match self {
            Convention::Lps => "LPS",
            Convention::Ras => "RAS",
        }
    }
}

impl fmt::Display for Convention {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An indexed triangle mesh. Coordinates in millimetres; after [`TriangleMesh::to_lps`] (which
/// the configuration loader always applies) they are in image-space LPS.
#[derive(Debug, Clone, PartialEq)]
pub struct TriangleMesh {
    /// Vertex positions, mm.
    pub positions_mm: Vec<Point3<f64>>,
    /// Counter-clockwise (outward-facing) triangles as indices into `positions_mm`.
    pub triangles: Vec<[u32; 3]>,
}

impl TriangleMesh {
    /// Checks the invariants every loaded mesh satisfies: at least one triangle, every index in
    /// range, every coordinate finite.
    pub fn validate(&self) -> Result<(), MeshProblem> {
        if self.triangles.is_empty() {
            return Err(MeshProblem::NoTriangles);
        }
        if let Some(vertex) = self
            .positions_mm
            .iter()
            .position(|p| !p.coords.iter().all(|c| c.is_finite()))
        {
            return Err(MeshProblem::NonFiniteVertex { vertex });
        }
        let vertex_count = self.positions_mm.len();
        for (triangle, indices) in self.triangles.iter().enumerate() {
            if let Some(&index) = indices.iter().find(|&&i| i as usize >= vertex_count) {
                return Err(MeshProblem::IndexOutOfRange {
                    triangle,
                    index,
                    vertex_count,
                });
            }
        }
        Ok(())
    }

    /// Converts coordinates written in `from` into LPS.
    pub fn to_lps(mut self, from: Convention) -> Self {
        for p in &mut self.positions_mm {
            *p = from.to_lps(*p);
        }
        self
    }

    /// Axis-aligned bounds `(min, max)`, or `None` for a mesh without vertices.
    pub fn bounds_mm(&self) -> Option<(Point3<f64>, Point3<f64>)> {
        let first = *self.positions_mm.first()?;
        Some(
            self.positions_mm
                .iter()
                .fold((first, first), |(lo, hi), p| (lo.inf(p), hi.sup(p))),
        )
    }
}

/// Mesh file formats, chosen by file extension (case-insensitive).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshFormat {
    /// Wavefront OBJ.
    Obj,
    /// STL, ASCII or binary.
    Stl,
    /// Stanford PLY, ASCII or binary.
    Ply,
}

impl MeshFormat {
    /// The format named by a path's extension.
    pub fn from_path(path: &Path) -> Option<MeshFormat> {
        let extension = path.extension()?.to_str()?.to_ascii_lowercase();
        match extension.as_str() {
            "obj" => Some(MeshFormat::Obj),
            "stl" => Some(MeshFormat::Stl),
            "ply" => Some(MeshFormat::Ply),
            _ => None,
        }
    }
}

/// A structural problem in mesh data.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MeshProblem {
    /// The mesh has no triangles.
    #[error("mesh has no triangles")]
    NoTriangles,
    /// A vertex coordinate is NaN or infinite.
    #[error("vertex {vertex} has a non-finite coordinate")]
    NonFiniteVertex {
        /// Index of the vertex.
        vertex: usize,
    },
    /// A triangle refers to a vertex that does not exist.
    #[error("triangle {triangle} refers to vertex {index}, but there are {vertex_count} vertices")]
    IndexOutOfRange {
        /// Index of the triangle.
        triangle: usize,
        /// The offending vertex index.
        index: u32,
        /// Number of vertices in the mesh.
        vertex_count: usize,
    },
    /// A PLY file lacks a required element or property.
    #[error("PLY file has no {0}")]
    MissingPlyData(&'static str),
    /// The mesh has more vertices than a `u32` index can address.
    #[error("mesh has too many vertices for 32-bit indices")]
    TooManyVertices,
}

/// Why a mesh could not be loaded or saved.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be opened, read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The mesh file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: io::Error,
    },
    /// The extension is not `.obj`, `.stl` or `.ply`.
    #[error("{}: unsupported mesh format (expected .obj, .stl or .ply)", path.display())]
    UnsupportedFormat {
        /// The mesh file.
        path: PathBuf,
    },
    /// The file is not valid in its format.
    #[error("{}: cannot parse {format:?} file: {reason}", path.display())]
    Parse {
        /// The mesh file.
        path: PathBuf,
        /// Its format.
        format: MeshFormat,
        /// The parser's message.
        reason: String,
    },
    /// The file parsed, but its content is not a valid triangle mesh.
    #[error("{}: {problem}", path.display())]
    Invalid {
        /// The mesh file.
        path: PathBuf,
        /// What is wrong.
        problem: MeshProblem,
    },
}

/// Reads and validates a mesh file; the format comes from the extension. Coordinates are
/// returned as written in the file (convert with [`TriangleMesh::to_lps`]).
pub fn load_mesh(path: &Path) -> Result<TriangleMesh, MeshError> {
    let format = MeshFormat::from_path(path).ok_or_else(|| MeshError::UnsupportedFormat {
        path: path.to_owned(),
    })?;
    let parse_error = |reason: String| MeshError::Parse {
        path: path.to_owned(),
        format,
        reason,
    };
    let io_error = |source| MeshError::Io {
        path: path.to_owned(),
        source,
    };
    let mesh = match format {
        MeshFormat::Obj => read_obj(path)?,
        MeshFormat::Stl => {
            let mut reader = BufReader::new(File::open(path).map_err(io_error)?);
            let stl = stl_io::read_stl(&mut reader).map_err(|e| parse_error(e.to_string()))?;
            TriangleMesh {
                positions_mm: stl
                    .vertices
                    .iter()
                    .map(|v| Point3::new(v[0].into(), v[1].into(), v[2].into()))
                    .collect(),
                triangles: stl
                    .faces
                    .iter()
                    .map(|f| {
                        let [a, b, c] = f.vertices.map(u32::try_from);
                        Ok([a?, b?, c?])
                    })
                    .collect::<Result<_, std::num::TryFromIntError>>()
                    .map_err(|_| MeshError::Invalid {
                        path: path.to_owned(),
                        problem: MeshProblem::TooManyVertices,
                    })?,
            }
        }
        MeshFormat::Ply => {
            let mut reader = BufReader::new(File::open(path).map_err(io_error)?);
            let parser = ply_rs_bw::parser::Parser::<ply_rs_bw::ply::DefaultElement>::new();
            let ply = parser
                .read_ply(&mut reader)
                .map_err(|e| parse_error(e.to_string()))?;
            mesh_from_ply(&ply).map_err(|problem| MeshError::Invalid {
                path: path.to_owned(),
                problem,
            })?
        }
    };
    mesh.validate().map_err(|problem| MeshError::Invalid {
        path: path.to_owned(),
        problem,
    })?;
    Ok(mesh)
}

/// `tobj` reports a missing file without its cause; reopen to get the OS error for the message.
fn open_error(path: &Path) -> io::Error {
    File::open(path)
        .err()
        .unwrap_or_else(|| io::Error::other("cannot open file"))
}

fn read_obj(path: &Path) -> Result<TriangleMesh, MeshError> {
    let options = tobj::LoadOptions {
        triangulate: true,
        ..Default::default()
    };
    // Materials are not used: colour and material come from the configuration.
    let (models, _materials) = tobj::load_obj(path, &options).map_err(|e| match e {
        tobj::LoadError::OpenFileFailed => MeshError::Io {
            path: path.to_owned(),
            source: open_error(path),
        },
        other => MeshError::Parse {
            path: path.to_owned(),
            format: MeshFormat::Obj,
            reason: other.to_string(),
        },
    })?;
    let mut mesh = TriangleMesh {
        positions_mm: Vec::new(),
        triangles: Vec::new(),
    };
    for model in models {
        let offset = u32::try_from(mesh.positions_mm.len()).map_err(|_| MeshError::Invalid {
            path: path.to_owned(),
            problem: MeshProblem::TooManyVertices,
        })?;
        mesh.positions_mm.extend(
            model
                .mesh
                .positions
                .chunks_exact(3)
                .map(|c| Point3::new(c[0].into(), c[1].into(), c[2].into())),
        );
        mesh.triangles.extend(
            model
                .mesh
                .indices
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]].map(|i| i.saturating_add(offset))),
        );
    }
    Ok(mesh)
}

fn scalar_f64(property: &Property) -> Option<f64> {
    match property {
        Property::Char(v) => Some(f64::from(*v)),
        Property::UChar(v) => Some(f64::from(*v)),
        Property::Short(v) => Some(f64::from(*v)),
        Property::UShort(v) => Some(f64::from(*v)),
        Property::Int(v) => Some(f64::from(*v)),
        Property::UInt(v) => Some(f64::from(*v)),
        Property::Float(v) => Some(f64::from(*v)),
        Property::Double(v) => Some(*v),
        _ => None,
    }
}

fn mesh_from_ply(
    ply: &ply_rs_bw::ply::Ply<ply_rs_bw::ply::DefaultElement>,
) -> Result<TriangleMesh, MeshProblem> {
    let vertices = ply
        .payload
        .get("vertex")
        .ok_or(MeshProblem::MissingPlyData("vertex element"))?;
    let coordinate = |vertex: &ply_rs_bw::ply::DefaultElement, axis: &'static str| {
        vertex
            .get(axis)
            .and_then(scalar_f64)
            .ok_or(MeshProblem::MissingPlyData(
                "numeric x, y, z vertex properties",
            ))
    };
    let positions_mm = vertices
        .iter()
        .map(|v| {
            Ok(Point3::new(
                coordinate(v, "x")?,
                coordinate(v, "y")?,
                coordinate(v, "z")?,
            ))
        })
        .collect::<Result<Vec<_>, MeshProblem>>()?;
    let faces = ply
        .payload
        .get("face")
        .ok_or(MeshProblem::MissingPlyData("face element"))?;
    let mut triangles = Vec::new();
    for face in faces {
        let polygon = face
            .get("vertex_indices")
            .or_else(|| face.get("vertex_index"))
            .and_then(Property::to_u32_list)
            .ok_or(MeshProblem::MissingPlyData("vertex_indices face property"))?;
        // Fan triangulation; faces with fewer than three vertices contribute nothing.
        if let Some((&first, rest)) = polygon.split_first() {
            triangles.extend(rest.windows(2).map(|pair| [first, pair[0], pair[1]]));
        }
    }
    Ok(TriangleMesh {
        positions_mm,
        triangles,
    })
}

/// Writes a mesh; the format comes from the extension (STL is written binary, PLY binary
/// little-endian). Coordinates are written as stored, in single precision for STL.
pub fn save_mesh(path: &Path, mesh: &TriangleMesh) -> Result<(), MeshError> {
    let format = MeshFormat::from_path(path).ok_or_else(|| MeshError::UnsupportedFormat {
        path: path.to_owned(),
    })?;
    mesh.validate().map_err(|problem| MeshError::Invalid {
        path: path.to_owned(),
        problem,
    })?;
    let io_error = |source| MeshError::Io {
        path: path.to_owned(),
        source,
    };
    let mut out = BufWriter::new(File::create(path).map_err(io_error)?);
    match format {
        MeshFormat::Obj => write_obj(&mut out, mesh),
        MeshFormat::Stl => write_stl(&mut out, mesh),
        MeshFormat::Ply => write_ply(&mut out, mesh),
    }
    .and_then(|()| out.flush())
    .map_err(io_error)
}

fn write_obj(out: &mut impl Write, mesh: &TriangleMesh) -> io::Result<()> {
    for p in &mesh.positions_mm {
        writeln!(out, "v {:.4} {:.4} {:.4}", p.x, p.y, p.z)?;
    }
    for [a, b, c] in &mesh.triangles {
        // OBJ indices are 1-based.
        writeln!(out, "f {} {} {}", a + 1, b + 1, c + 1)?;
    }
    Ok(())
}

// STL and PLY store single-precision coordinates; the narrowing is the format's.
#[allow(clippy::cast_possible_truncation)]
fn to_f32(p: &Point3<f64>) -> [f32; 3] {
    [p.x as f32, p.y as f32, p.z as f32]
}

fn write_stl(out: &mut impl Write, mesh: &TriangleMesh) -> io::Result<()> {
    let corner = |i: u32| {
        mesh.positions_mm
            .get(i as usize)
            .map(to_f32)
            .ok_or_else(|| io::Error::other("triangle index out of range"))
    };
    let triangles = mesh
        .triangles
        .iter()
        .map(|&[a, b, c]| {
            let (pa, pb, pc) = (corner(a)?, corner(b)?, corner(c)?);
            let normal = triangle_normal(&mesh.positions_mm, [a, b, c]).map(|n| to_f32(&n));
            Ok(stl_io::Triangle {
                normal: stl_io::Vector::new(normal.unwrap_or([0.0; 3])),
                vertices: [pa, pb, pc].map(stl_io::Vector::new),
            })
        })
        .collect::<io::Result<Vec<_>>>()?;
    stl_io::write_stl(out, triangles.iter())
}

fn triangle_normal(positions: &[Point3<f64>], [a, b, c]: [u32; 3]) -> Option<Point3<f64>> {
    let (pa, pb, pc) = (
        positions.get(a as usize)?,
        positions.get(b as usize)?,
        positions.get(c as usize)?,
    );
    let n = (pb - pa).cross(&(pc - pa)).try_normalize(0.0)?;
    Some(Point3::from(n))
}

fn write_ply(out: &mut impl Write, mesh: &TriangleMesh) -> io::Result<()> {
    write!(
        out,
        "ply\nformat binary_little_endian 1.0\ncomment surgnav mesh, mm\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         element face {}\nproperty list uchar uint vertex_indices\nend_header\n",
        mesh.positions_mm.len(),
        mesh.triangles.len()
    )?;
    for p in &mesh.positions_mm {
        for c in to_f32(p) {
            out.write_all(&c.to_le_bytes())?;
        }
    }
    for triangle in &mesh.triangles {
        out.write_all(&[3])?;
        for i in triangle {
            out.write_all(&i.to_le_bytes())?;
        }
    }
    Ok(())
}
