#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
//! Mesh readers for each format, round trips through the writers, validation, and the RAS↔LPS
//! conversion.

use nalgebra::Point3;
use proptest::prelude::*;
use surgnav_config::Convention;
use surgnav_config::mesh::{MeshError, MeshProblem, TriangleMesh, load_mesh, save_mesh};

/// STL and PLY store single precision; coordinates below 1 m survive to this.
const F32_TOLERANCE_MM: f64 = 1e-4;

fn tetrahedron() -> TriangleMesh {
    TriangleMesh {
        positions_mm: vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(10.5, 0.0, 0.0),
            Point3::new(0.0, 20.25, 0.0),
            Point3::new(0.0, 0.0, -30.125),
        ],
        triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
    }
}

/// Same triangles over the same positions, allowing readers to reorder or merge vertices.
fn assert_same_geometry(a: &TriangleMesh, b: &TriangleMesh) {
    assert_eq!(a.triangles.len(), b.triangles.len());
    let corners = |m: &TriangleMesh| -> Vec<[Point3<f64>; 3]> {
        m.triangles
            .iter()
            .map(|t| t.map(|i| m.positions_mm[i as usize]))
            .collect()
    };
    for (ta, tb) in corners(a).iter().zip(corners(b).iter()) {
        for (pa, pb) in ta.iter().zip(tb) {
            assert!((pa - pb).norm() < F32_TOLERANCE_MM, "{pa} vs {pb}");
        }
    }
}

fn round_trip(extension: &str) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(format!("tetra.{extension}"));
    save_mesh(&path, &tetrahedron()).unwrap();
    let loaded = load_mesh(&path).unwrap();
    assert_same_geometry(&tetrahedron(), &loaded);
}

#[test]
fn obj_round_trips() {
    round_trip("obj");
}

#[test]
fn binary_stl_round_trips() {
    round_trip("stl");
}

#[test]
fn binary_ply_round_trips() {
    round_trip("ply");
}

#[test]
fn reads_ascii_stl() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.STL");
    std::fs::write(
        &path,
        "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid t\n",
    )
    .unwrap();
    let mesh = load_mesh(&path).unwrap();
    assert_eq!(mesh.triangles.len(), 1);
    assert_eq!(mesh.positions_mm.len(), 3);
}

#[test]
fn reads_ascii_ply_and_triangulates_quads() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("q.ply");
    std::fs::write(
        &path,
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\nproperty double z\n\
         element face 1\nproperty list uchar int vertex_indices\nend_header\n\
         0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
    )
    .unwrap();
    let mesh = load_mesh(&path).unwrap();
    assert_eq!(mesh.triangles, vec![[0, 1, 2], [0, 2, 3]]);
}

#[test]
fn reads_obj_polygons_as_triangles() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("q.obj");
    std::fs::write(&path, "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n").unwrap();
    assert_eq!(load_mesh(&path).unwrap().triangles.len(), 2);
}

#[test]
fn rejects_out_of_range_indices() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.ply");
    std::fs::write(
        &path,
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
         element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
    )
    .unwrap();
    let error = load_mesh(&path).unwrap_err();
    assert!(
        matches!(
            error,
            MeshError::Invalid {
                problem: MeshProblem::IndexOutOfRange { index: 7, .. },
                ..
            }
        ),
        "{error}"
    );
}

#[test]
fn rejects_meshes_without_triangles_and_non_finite_vertices() {
    let empty = TriangleMesh {
        positions_mm: vec![Point3::origin()],
        triangles: vec![],
    };
    assert_eq!(empty.validate(), Err(MeshProblem::NoTriangles));
    let mut nan = tetrahedron();
    nan.positions_mm[2].y = f64::NAN;
    assert_eq!(
        nan.validate(),
        Err(MeshProblem::NonFiniteVertex { vertex: 2 })
    );
}

#[test]
fn missing_and_unsupported_files_are_named() {
    let error = load_mesh(std::path::Path::new("/no/such/head.obj")).unwrap_err();
    assert!(matches!(error, MeshError::Io { .. }), "{error}");
    assert!(error.to_string().contains("/no/such/head.obj"));
    let error = load_mesh(std::path::Path::new("head.vtk")).unwrap_err();
    assert!(matches!(error, MeshError::UnsupportedFormat { .. }));
}

#[test]
fn ras_to_lps_negates_x_and_y() {
    let ras = Point3::new(10.0, 20.0, 30.0);
    assert_eq!(Convention::Ras.to_lps(ras), Point3::new(-10.0, -20.0, 30.0));
    assert_eq!(Convention::Lps.to_lps(ras), ras);
    let mesh = tetrahedron().to_lps(Convention::Ras);
    assert_eq!(mesh.positions_mm[1], Point3::new(-10.5, 0.0, 0.0));
    // A rotation, not a reflection: triangle order (winding) is kept.
    assert_eq!(mesh.triangles, tetrahedron().triangles);
}

proptest! {
    #[test]
    fn convention_conversion_is_an_involution(x in -1e4..1e4f64, y in -1e4..1e4f64, z in -1e4..1e4f64) {
        let p = Point3::new(x, y, z);
        for c in [Convention::Lps, Convention::Ras] {
            prop_assert_eq!(c.from_lps(c.to_lps(p)), p);
        }
    }
}
