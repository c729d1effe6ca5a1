//! Writes the phantom meshes used by the example configurations in `config/examples/meshes/`:
//!
//! - `head_skin.obj`: the head phantom, an ellipsoid with semi-axes 75 mm (left-right), 95 mm
//!   (anterior-posterior) and 110 mm (inferior-superior) centred at the origin, LPS.
//! - `ventricles.ply`: two lateral-ventricle stand-ins, ellipsoids with semi-axes 11, 38, 13 mm
//!   centred at (±14, 5, 26) mm, LPS.
//! - `torso.stl` (binary): the torso phantom, a closed elliptic cylinder with semi-axes 160 mm
//!   (left-right) and 110 mm (anterior-posterior), 500 mm tall, centred at the origin, written
//!   in RAS as a 3D Slicer export would be.
//! - `cube.stl` (ASCII): a 100 mm cube for the minimal example.
//!
//! Run from the workspace root: `cargo run -p surgnav-config --example generate_phantoms`.
//! The landmark and trajectory coordinates in the example TOML files lie on these analytic
//! surfaces; `tests/examples.rs` checks them against the written meshes.

use std::f64::consts::PI;
use std::path::Path;

use nalgebra::Point3;
use surgnav_config::Convention;
use surgnav_config::mesh::{TriangleMesh, save_mesh};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/meshes");
    std::fs::create_dir_all(&dir)?;

    save_mesh(
        &dir.join("head_skin.obj"),
        &ellipsoid(Point3::origin(), [75.0, 95.0, 110.0], 64, 32),
    )?;

    let mut ventricles = ellipsoid(Point3::new(14.0, 5.0, 26.0), [11.0, 38.0, 13.0], 24, 12);
    append(
        &mut ventricles,
        ellipsoid(Point3::new(-14.0, 5.0, 26.0), [11.0, 38.0, 13.0], 24, 12),
    );
    save_mesh(&dir.join("ventricles.ply"), &ventricles)?;

    let torso = elliptic_cylinder(160.0, 110.0, 250.0, 96, 20).to_lps(Convention::Ras);
    save_mesh(&dir.join("torso.stl"), &torso)?;

    std::fs::write(dir.join("cube.stl"), ascii_stl_cube(50.0))?;
    Ok(())
}

/// A UV ellipsoid with outward-facing triangles.
fn ellipsoid(centre: Point3<f64>, [a, b, c]: [f64; 3], segments: u32, rings: u32) -> TriangleMesh {
    let mut positions_mm = vec![centre + nalgebra::Vector3::new(0.0, 0.0, -c)];
    for ring in 1..rings {
        let polar = PI * f64::from(ring) / f64::from(rings); // from the south pole
        for segment in 0..segments {
            let azimuth = 2.0 * PI * f64::from(segment) / f64::from(segments);
            positions_mm.push(Point3::new(
                centre.x + a * polar.sin() * azimuth.cos(),
                centre.y + b * polar.sin() * azimuth.sin(),
                centre.z - c * polar.cos(),
            ));
        }
    }
    let north = u32::try_from(positions_mm.len()).unwrap_or(u32::MAX);
    positions_mm.push(centre + nalgebra::Vector3::new(0.0, 0.0, c));
    let at = |ring: u32, segment: u32| 1 + (ring - 1) * segments + segment % segments;
    let mut triangles = Vec::new();
    for s in 0..segments {
        triangles.push([0, at(1, s + 1), at(1, s)]);
        triangles.push([north, at(rings - 1, s), at(rings - 1, s + 1)]);
        for ring in 1..rings - 1 {
            triangles.push([at(ring, s), at(ring, s + 1), at(ring + 1, s + 1)]);
            triangles.push([at(ring, s), at(ring + 1, s + 1), at(ring + 1, s)]);
        }
    }
    TriangleMesh {
        positions_mm,
        triangles,
    }
}

/// A closed elliptic cylinder along z from `-half_height` to `half_height`, flat caps.
fn elliptic_cylinder(a: f64, b: f64, half_height: f64, segments: u32, stacks: u32) -> TriangleMesh {
    let mut positions_mm = Vec::new();
    for stack in 0..=stacks {
        let z = -half_height + 2.0 * half_height * f64::from(stack) / f64::from(stacks);
        for segment in 0..segments {
            let t = 2.0 * PI * f64::from(segment) / f64::from(segments);
            positions_mm.push(Point3::new(a * t.cos(), b * t.sin(), z));
        }
    }
    let bottom = u32::try_from(positions_mm.len()).unwrap_or(u32::MAX);
    positions_mm.push(Point3::new(0.0, 0.0, -half_height));
    positions_mm.push(Point3::new(0.0, 0.0, half_height));
    let top = bottom + 1;
    let at = |stack: u32, segment: u32| stack * segments + segment % segments;
    let mut triangles = Vec::new();
    for s in 0..segments {
        for stack in 0..stacks {
            triangles.push([at(stack, s), at(stack, s + 1), at(stack + 1, s + 1)]);
            triangles.push([at(stack, s), at(stack + 1, s + 1), at(stack + 1, s)]);
        }
        triangles.push([bottom, at(0, s + 1), at(0, s)]);
        triangles.push([top, at(stacks, s), at(stacks, s + 1)]);
    }
    TriangleMesh {
        positions_mm,
        triangles,
    }
}

fn append(mesh: &mut TriangleMesh, other: TriangleMesh) {
    let offset = u32::try_from(mesh.positions_mm.len()).unwrap_or(u32::MAX);
    mesh.positions_mm.extend(other.positions_mm);
    mesh.triangles
        .extend(other.triangles.into_iter().map(|t| t.map(|i| i + offset)));
}

fn ascii_stl_cube(half: f64) -> String {
    // Each face: outward normal and two counter-clockwise triangles.
    let faces: [([f64; 3], [[f64; 3]; 4]); 6] = [
        (
            [1.0, 0.0, 0.0],
            [
                [1.0, -1.0, -1.0],
                [1.0, 1.0, -1.0],
                [1.0, 1.0, 1.0],
                [1.0, -1.0, 1.0],
            ],
        ),
        (
            [-1.0, 0.0, 0.0],
            [
                [-1.0, 1.0, -1.0],
                [-1.0, -1.0, -1.0],
                [-1.0, -1.0, 1.0],
                [-1.0, 1.0, 1.0],
            ],
        ),
        (
            [0.0, 1.0, 0.0],
            [
                [1.0, 1.0, -1.0],
                [-1.0, 1.0, -1.0],
                [-1.0, 1.0, 1.0],
                [1.0, 1.0, 1.0],
            ],
        ),
        (
            [0.0, -1.0, 0.0],
            [
                [-1.0, -1.0, -1.0],
                [1.0, -1.0, -1.0],
                [1.0, -1.0, 1.0],
                [-1.0, -1.0, 1.0],
            ],
        ),
        (
            [0.0, 0.0, 1.0],
            [
                [-1.0, -1.0, 1.0],
                [1.0, -1.0, 1.0],
                [1.0, 1.0, 1.0],
                [-1.0, 1.0, 1.0],
            ],
        ),
        (
            [0.0, 0.0, -1.0],
            [
                [-1.0, 1.0, -1.0],
                [1.0, 1.0, -1.0],
                [1.0, -1.0, -1.0],
                [-1.0, -1.0, -1.0],
            ],
        ),
    ];
    let mut out = String::from("solid cube\n");
    for (n, q) in faces {
        for [i, j, k] in [[0, 1, 2], [0, 2, 3]] {
            out += &format!(
                "  facet normal {} {} {}\n    outer loop\n",
                n[0], n[1], n[2]
            );
            for v in [q[i], q[j], q[k]] {
                out += &format!(
                    "      vertex {} {} {}\n",
                    v[0] * half,
                    v[1] * half,
                    v[2] * half
                );
            }
            out += "    endloop\n  endfacet\n";
        }
    }
    out + "endsolid cube\n"
}
