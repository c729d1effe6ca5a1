//! A human-readable summary of an [`Application`], printed by `surgnav-server config check`.

use std::fmt::{self, Write};

use crate::schema::{Application, BodyKind, Shaft, Tip, TipCalibration, TrackingPolicy};

impl Application {
    /// What the file describes, one item per line.
    pub fn summary(&self) -> String {
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = self.write_summary(&mut out);
        out
    }

    fn write_summary(&self, out: &mut String) -> fmt::Result {
        writeln!(out, "{} ({})", self.name, self.source.display())?;
        if let Some(description) = &self.description {
            writeln!(out, "  {description}")?;
        }
        writeln!(
            out,
            "coordinates written in {}, held in LPS (mm)",
            self.coordinates
        )?;

        writeln!(out, "markers: {}", self.markers.len())?;
        for m in &self.markers {
            writeln!(
                out,
                "  {}: {} id {}, edge {} mm",
                m.name, m.family, m.id, m.edge_mm
            )?;
        }

        writeln!(out, "bodies: {}", self.bodies.len())?;
        for b in &self.bodies {
            let tracking = match b.tracking {
                TrackingPolicy::Hold => "hold".to_owned(),
                TrackingPolicy::HoldFor { duration_s } => format!("hold for {duration_s} s"),
                TrackingPolicy::Drop => "drop".to_owned(),
            };
            let markers: Vec<_> = b.markers.iter().map(|m| m.marker.name.as_str()).collect();
            writeln!(
                out,
                "  {} ({}): markers [{}], when unseen: {tracking}",
                b.name,
                b.kind.name(),
                markers.join(", ")
            )?;
            match &b.kind {
                BodyKind::Calibrator { holes } => {
                    let holes: Vec<_> = holes
                        .iter()
                        .map(|h| format!("{} ⌀{} mm", h.name, h.diameter_mm))
                        .collect();
                    writeln!(out, "    holes: {}", holes.join(", "))?;
                }
                BodyKind::StaticReference {
                    body_from_divot,
                    cylinder,
                } => {
                    if let Some(divot) = body_from_divot {
                        let t = divot.translation.vector;
                        writeln!(out, "    divot at [{:.1}, {:.1}, {:.1}] mm", t.x, t.y, t.z)?;
                    }
                    if let Some(c) = cylinder {
                        writeln!(out, "    cylinder ⌀{} mm", c.diameter_mm)?;
                    }
                }
                BodyKind::Tool | BodyKind::Pointer | BodyKind::PatientReference => {}
            }
        }

        writeln!(out, "tools: {}", self.tools.len())?;
        for t in &self.tools {
            let tip = match &t.tip {
                Tip::Design { tip_in_body_mm: p } => {
                    format!("tip by design at [{:.1}, {:.1}, {:.1}] mm", p.x, p.y, p.z)
                }
                Tip::Calibrate(TipCalibration::Pivot { reference: None }) => {
                    "tip by pivot calibration".to_owned()
                }
                Tip::Calibrate(TipCalibration::Pivot {
                    reference: Some(reference),
                }) => format!("tip by pivot calibration in a divot on `{reference}`"),
                Tip::Calibrate(TipCalibration::Calibrator { calibrator }) => {
                    format!("tip by calibrator `{calibrator}`")
                }
                Tip::Calibrate(TipCalibration::MarkerToMarker { reference }) => {
                    format!("tip by marker-to-marker with `{reference}`")
                }
            };
            let shaft = match &t.shaft {
                Shaft::Design {
                    direction_in_body: d,
                } => format!("shaft by design [{:.3}, {:.3}, {:.3}]", d.x, d.y, d.z),
                Shaft::Spin => "shaft by spin calibration".to_owned(),
                Shaft::Unknown => "shaft unknown".to_owned(),
            };
            writeln!(out, "  {} on {}: {tip}, {shaft}", t.name, t.body)?;
        }

        writeln!(out, "models: {}", self.models.len())?;
        for m in &self.models {
            writeln!(
                out,
                "  {}: {} ({}), {} vertices, {} triangles, {} {:?} opacity {}{}",
                m.name,
                m.file.display(),
                m.convention,
                m.mesh.positions_mm.len(),
                m.mesh.triangles.len(),
                m.colour,
                m.material,
                m.opacity,
                if m.visible { "" } else { ", hidden" }
            )?;
        }

        let registering: Vec<_> = self
            .registration_landmarks()
            .map(|l| l.name.as_str())
            .collect();
        writeln!(
            out,
            "landmarks: {} ({} register: {})",
            self.landmarks.len(),
            registering.len(),
            registering.join(", ")
        )?;

        writeln!(out, "trajectories: {}", self.trajectories.len())?;
        for t in &self.trajectories {
            writeln!(
                out,
                "  {}: {:.1} mm, {} guide disks",
                t.name,
                t.length_mm(),
                t.guide_disks.len()
            )?;
        }

        writeln!(out, "incision lines: {}", self.incisions.len())?;
        for i in &self.incisions {
            writeln!(
                out,
                "  {}: {} points, {:.1} mm",
                i.name,
                i.points_mm.len(),
                i.length_mm()
            )?;
        }

        let c = &self.capture;
        writeln!(
            out,
            "capture: pivot {} s, spin {} s, calibrator {} s per hole, marker-to-marker {} s, landmark {} s each",
            c.pivot_s, c.spin_s, c.calibrator_s, c.marker_to_marker_s, c.landmark_s
        )
    }
}
