//! Render meshes: triangle lists with smooth normals in an item's own frame (mm), built from the
//! configuration's [`TriangleMesh`] (checked again here: a scene may be fed meshes that never
//! passed the configuration loader) or generated for landmarks, trajectories, incision lines and
//! tool extensions (spheres, tubes, disks).
//!
//! Positions are stored as `f32` relative to the item's frame; items sit within a metre or two of
//! their frame's origin, where `f32` resolves well under a micrometre.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use nalgebra::{Point3, Unit, UnitQuaternion, Vector3};
use surgnav_config::mesh::{MeshProblem, TriangleMesh};

/// Segments around generated tubes and spheres: smooth at a few hundred pixels.
const ROUND_SEGMENTS: u32 = 20;
/// Rings of a generated sphere, pole to pole.
const SPHERE_RINGS: u32 = 12;
/// Segments round a polyline's tubes and joints.
const POLYLINE_SEGMENTS: u32 = 8;
/// Rings of a polyline's joint spheres.
const POLYLINE_RINGS: u32 = 4;

static NEXT_MESH_ID: AtomicU64 = AtomicU64::new(1);

/// A triangle mesh ready for upload.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderMesh {
    id: u64,
    /// Vertex positions in the item's frame, mm.
    pub positions_mm: Vec<[f32; 3]>,
    /// Unit vertex normals (area-weighted averages of the adjacent faces).
    pub normals: Vec<[f32; 3]>,
    /// Counter-clockwise (outward) triangles.
    pub indices: Vec<u32>,
    /// Centroid of the vertices (mm), for back-to-front sorting.
    pub centroid_mm: Point3<f64>,
    /// Closed, consistently wound and outward facing: every edge is shared by exactly two
    /// triangles that traverse it in opposite directions, and the enclosed volume is positive.
    /// Only such meshes may have their back faces culled (they are never seen from behind).
    pub closed_outward: bool,
}

impl RenderMesh {
    /// An id unique to this mesh's content for the process lifetime (the GPU cache key).
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }

    /// Builds a render mesh from a configuration mesh.
    ///
    /// # Errors
    /// The [`MeshProblem`] of an empty mesh, a non-finite vertex or an index out of range.
    pub fn from_triangle_mesh(mesh: &TriangleMesh) -> Result<Arc<Self>, MeshProblem> {
        mesh.validate()?;
        let positions: Vec<Point3<f64>> = mesh.positions_mm.clone();
        let triangles: Vec<[u32; 3]> = mesh.triangles.clone();
        Ok(Arc::new(Self::build(positions, &triangles)))
    }

    fn build(positions: Vec<Point3<f64>>, triangles: &[[u32; 3]]) -> Self {
        let mut normals = vec![Vector3::<f64>::zeros(); positions.len()];
        for t in triangles {
            let [a, b, c] = t.map(|i| positions[i as usize]);
            // The cross product's length is twice the area: area weighting for free.
            let face = (b - a).cross(&(c - a));
            for &i in t {
                normals[i as usize] += face;
            }
        }
        let centroid_mm = if positions.is_empty() {
            Point3::origin()
        } else {
            Point3::from(
                positions.iter().map(|p| p.coords).sum::<Vector3<f64>>() / positions.len() as f64,
            )
        };
        let closed_outward = is_closed_outward(&positions, triangles);
        Self {
            closed_outward,
            id: NEXT_MESH_ID.fetch_add(1, Ordering::Relaxed),
            positions_mm: positions
                .iter()
                .map(|p| p.coords.cast::<f32>().into())
                .collect(),
            normals: normals
                .iter()
                .map(|n| {
                    n.try_normalize(1e-12)
                        .unwrap_or_else(Vector3::z)
                        .cast::<f32>()
                        .into()
                })
                .collect(),
            indices: triangles.iter().flatten().copied().collect(),
            centroid_mm,
        }
    }
}

/// Whether every directed edge has exactly one opposite twin (a closed, consistently oriented
/// surface) and the signed volume (divergence theorem) is positive (normals outward).
fn is_closed_outward(positions: &[Point3<f64>], triangles: &[[u32; 3]]) -> bool {
    let mut edges: std::collections::HashMap<(u32, u32), u32> =
        std::collections::HashMap::with_capacity(triangles.len() * 3);
    for t in triangles {
        for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
            *edges.entry((a, b)).or_insert(0) += 1;
        }
    }
    let paired = edges
        .iter()
        .all(|(&(a, b), &count)| count == 1 && edges.get(&(b, a)) == Some(&1));
    if !paired || triangles.is_empty() {
        return false;
    }
    let volume: f64 = triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| positions[i as usize].coords);
            a.dot(&b.cross(&c))
        })
        .sum();
    volume > 0.0
}

/// Collects generated shapes into one mesh.
#[derive(Debug)]
pub struct MeshBuilder {
    positions: Vec<Point3<f64>>,
    triangles: Vec<[u32; 3]>,
    segments: u32,
    rings: u32,
}

impl Default for MeshBuilder {
    fn default() -> Self {
        Self {
            positions: Vec::new(),
            triangles: Vec::new(),
            segments: ROUND_SEGMENTS,
            rings: SPHERE_RINGS,
        }
    }
}

impl MeshBuilder {
    /// An empty builder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Whether nothing was added.
    pub fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }

    /// Segments round tubes and spheres and rings of spheres for the shapes added next
    /// (at least 3 and 2).
    pub fn resolution(&mut self, segments: u32, rings: u32) -> &mut Self {
        self.segments = segments.max(3);
        self.rings = rings.max(2);
        self
    }

    fn base(&self) -> u32 {
        // Generated shapes stay far below u32::MAX vertices.
        u32::try_from(self.positions.len()).unwrap_or(u32::MAX)
    }

    /// A UV sphere.
    pub fn sphere(&mut self, centre_mm: Point3<f64>, radius_mm: f64) -> &mut Self {
        let (segments, rings) = (self.segments, self.rings);
        let base = self.base();
        for ring in 0..=rings {
            let theta = std::f64::consts::PI * f64::from(ring) / f64::from(rings);
            for seg in 0..segments {
                let phi = std::f64::consts::TAU * f64::from(seg) / f64::from(segments);
                let direction = Vector3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                self.positions.push(centre_mm + direction * radius_mm);
            }
        }
        for ring in 0..rings {
            for seg in 0..segments {
                let next = (seg + 1) % segments;
                let a = base + ring * segments + seg;
                let b = base + ring * segments + next;
                let c = base + (ring + 1) * segments + seg;
                let d = base + (ring + 1) * segments + next;
                self.triangles.push([a, c, b]);
                self.triangles.push([b, c, d]);
            }
        }
        self
    }

    /// A closed cylinder of `radius_mm` from `from_mm` to `to_mm` (nothing if they coincide).
    pub fn tube(&mut self, from_mm: Point3<f64>, to_mm: Point3<f64>, radius_mm: f64) -> &mut Self {
        let Some(axis) = Unit::try_new(to_mm - from_mm, 1e-9) else {
            return self;
        };
        let rotation = UnitQuaternion::rotation_between_axis(&Vector3::z_axis(), &axis)
            .unwrap_or_else(|| {
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            });
        let segments = self.segments;
        let ring = |centre: Point3<f64>, seg: u32| {
            let phi = std::f64::consts::TAU * f64::from(seg) / f64::from(segments);
            centre + rotation * Vector3::new(phi.cos(), phi.sin(), 0.0) * radius_mm
        };
        // Side vertices are separate from cap vertices so the normals stay sharp at the rims.
        let base = self.base();
        for seg in 0..segments {
            self.positions.push(ring(from_mm, seg));
            self.positions.push(ring(to_mm, seg));
        }
        for seg in 0..segments {
            let next = (seg + 1) % segments;
            let (a0, a1) = (base + 2 * seg, base + 2 * seg + 1);
            let (b0, b1) = (base + 2 * next, base + 2 * next + 1);
            self.triangles.push([a0, b0, a1]);
            self.triangles.push([b0, b1, a1]);
        }
        for (centre, outward) in [(from_mm, false), (to_mm, true)] {
            let cap = self.base();
            self.positions.push(centre);
            for seg in 0..segments {
                self.positions.push(ring(centre, seg));
            }
            for seg in 0..segments {
                let (a, b) = (cap + 1 + seg, cap + 1 + (seg + 1) % segments);
                self.triangles
                    .push(if outward { [cap, a, b] } else { [cap, b, a] });
            }
        }
        self
    }

    /// A flat disk of `radius_mm` and `thickness_mm` centred on `centre_mm`, facing `normal`.
    pub fn disk(
        &mut self,
        centre_mm: Point3<f64>,
        normal: &Unit<Vector3<f64>>,
        radius_mm: f64,
        thickness_mm: f64,
    ) -> &mut Self {
        let half = normal.into_inner() * (thickness_mm / 2.0);
        self.tube(centre_mm - half, centre_mm + half, radius_mm)
    }

    /// A polyline as tubes with spheres at the joints, coarser than other shapes (it is thin: a
    /// few pixels wide at arm's length).
    pub fn polyline(&mut self, points_mm: &[Point3<f64>], radius_mm: f64) -> &mut Self {
        let (segments, rings) = (self.segments, self.rings);
        self.resolution(POLYLINE_SEGMENTS, POLYLINE_RINGS);
        for pair in points_mm.windows(2) {
            self.tube(pair[0], pair[1], radius_mm);
        }
        for p in points_mm {
            self.sphere(*p, radius_mm);
        }
        self.resolution(segments, rings)
    }

    /// The mesh.
    pub fn build(self) -> Arc<RenderMesh> {
        Arc::new(RenderMesh::build(self.positions, &self.triangles))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests may panic

    use super::*;

    #[test]
    fn generated_normals_point_outwards() {
        let mut builder = MeshBuilder::new();
        builder.sphere(Point3::new(1.0, 2.0, 3.0), 5.0).tube(
            Point3::new(0.0, 0.0, 20.0),
            Point3::new(0.0, 10.0, 40.0),
            2.0,
        );
        let mesh = builder.build();
        for t in mesh.indices.chunks(3) {
            let [a, b, c] = [t[0], t[1], t[2]]
                .map(|i| Vector3::from(mesh.positions_mm[i as usize]).cast::<f64>());
            let face = (b - a).cross(&(c - a));
            if face.norm() < 1e-9 {
                continue; // degenerate pole triangles
            }
            let centre = (a + b + c) / 3.0;
            let outward = if centre.z < 10.0 {
                centre - Vector3::new(1.0, 2.0, 3.0)
            } else {
                // Tube: away from the axis, or along it on the caps.
                let axis = Vector3::new(0.0, 10.0, 20.0).normalize();
                let rel = centre - Vector3::new(0.0, 0.0, 20.0);
                let radial = rel - axis * rel.dot(&axis);
                if radial.norm() > 1.9 {
                    radial
                } else {
                    axis * (rel.dot(&axis) - 11.0)
                }
            };
            assert!(face.dot(&outward) > 0.0, "inward triangle at {centre:?}");
        }
    }

    #[test]
    fn closed_outward_meshes_are_recognised_and_others_are_not() {
        let cube = |flip: bool| {
            let p = |x: f64, y: f64, z: f64| Point3::new(x, y, z);
            let mut triangles = vec![
                [0, 2, 1],
                [0, 3, 2],
                [4, 5, 6],
                [4, 6, 7],
                [0, 1, 5],
                [0, 5, 4],
                [2, 3, 7],
                [2, 7, 6],
                [1, 2, 6],
                [1, 6, 5],
                [0, 4, 7],
                [0, 7, 3],
            ];
            if flip {
                for t in &mut triangles {
                    t.swap(1, 2);
                }
            }
            TriangleMesh {
                positions_mm: vec![
                    p(0.0, 0.0, 0.0),
                    p(1.0, 0.0, 0.0),
                    p(1.0, 1.0, 0.0),
                    p(0.0, 1.0, 0.0),
                    p(0.0, 0.0, 1.0),
                    p(1.0, 0.0, 1.0),
                    p(1.0, 1.0, 1.0),
                    p(0.0, 1.0, 1.0),
                ],
                triangles,
            }
        };
        assert!(
            RenderMesh::from_triangle_mesh(&cube(false))
                .unwrap()
                .closed_outward
        );
        assert!(
            !RenderMesh::from_triangle_mesh(&cube(true))
                .unwrap()
                .closed_outward,
            "inside out"
        );
        let mut open = cube(false);
        open.triangles.pop();
        assert!(
            !RenderMesh::from_triangle_mesh(&open)
                .unwrap()
                .closed_outward,
            "a hole"
        );
    }

    #[test]
    fn configuration_meshes_are_checked_again() {
        let nan = TriangleMesh {
            positions_mm: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(f64::NAN, 0.0, 0.0),
                Point3::new(0.0, 1.0, 0.0),
            ],
            triangles: vec![[0, 1, 2]],
        };
        assert_eq!(
            RenderMesh::from_triangle_mesh(&nan).unwrap_err(),
            MeshProblem::NonFiniteVertex { vertex: 1 }
        );
        let empty = TriangleMesh {
            positions_mm: vec![],
            triangles: vec![],
        };
        assert_eq!(
            RenderMesh::from_triangle_mesh(&empty).unwrap_err(),
            MeshProblem::NoTriangles
        );
    }
}
