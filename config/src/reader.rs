//! Strict, located reading of the spanned TOML tree.
//!
//! The document is parsed with `toml::de::DeTable`, which keeps the byte span of every key and
//! value. [`Node`] and [`Table`] read typed values out of it and record a diagnostic at the
//! exact value (or key) for every problem, returning `None` so that reading goes on and all
//! problems are reported. We read the tree by hand rather than through serde because serde
//! stops at the first error and its unknown-field message cannot say "missing unit suffix".
//!
//! A [`Table`] remembers which keys were asked for; [`Table::finish`] reports every other key as
//! unknown, suggesting the unit-suffixed key (`edge` → `edge_mm`), the right unit (`edge_cm` →
//! `edge_mm`) or a near spelling (`color` → `colour`).

use std::ops::Range;

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use toml::Spanned;
use toml::de::{DeTable, DeValue};

use crate::diagnostic::Sink;

/// The unit suffixes used in key names, with the unit they denote.
const UNIT_SUFFIXES: [(&str, &str); 3] = [
    ("_mm", "millimetres"),
    ("_deg", "degrees"),
    ("_s", "seconds"),
];

/// Directions shorter than this are rejected as zero vectors before normalisation.
const MIN_DIRECTION_NORM: f64 = 1e-9;

/// A value in the document together with its key path.
#[derive(Clone)]
pub(crate) struct Node<'t, 'i> {
    value: &'t Spanned<DeValue<'i>>,
    pub(crate) path: String,
}

impl<'t, 'i> Node<'t, 'i> {
    pub(crate) fn span(&self) -> Range<usize> {
        self.value.span()
    }

    fn error(&self, sink: &mut Sink<'_>, message: impl Into<String>) {
        sink.error(&self.span(), &self.path, message);
    }

    fn wrong_type(&self, sink: &mut Sink<'_>, expected: &str) {
        let found = self.value.get_ref().type_str();
        self.error(sink, format!("expected {expected}, found {found}"));
    }

    pub(crate) fn string(&self, sink: &mut Sink<'_>) -> Option<&'t str> {
        let s = self.value.get_ref().as_str();
        if s.is_none() {
            self.wrong_type(sink, "a string");
        }
        s
    }

    /// A non-empty string, used for names.
    pub(crate) fn name(&self, sink: &mut Sink<'_>) -> Option<&'t str> {
        let s = self.string(sink)?;
        if s.trim().is_empty() {
            self.error(sink, "must not be empty");
            return None;
        }
        Some(s)
    }

    pub(crate) fn boolean(&self, sink: &mut Sink<'_>) -> Option<bool> {
        let b = self.value.get_ref().as_bool();
        if b.is_none() {
            self.wrong_type(sink, "true or false");
        }
        b
    }

    pub(crate) fn integer(&self, sink: &mut Sink<'_>) -> Option<i64> {
        let Some(integer) = self.value.get_ref().as_integer() else {
            self.wrong_type(sink, "an integer");
            return None;
        };
        let parsed = i64::from_str_radix(integer.as_str(), integer.radix()).ok();
        if parsed.is_none() {
            self.error(sink, format!("integer {integer} is out of range"));
        }
        parsed
    }

    /// A finite number; integers are accepted.
    pub(crate) fn number(&self, sink: &mut Sink<'_>) -> Option<f64> {
        let parsed = match self.value.get_ref() {
            DeValue::Integer(i) => i64::from_str_radix(i.as_str(), i.radix())
                .ok()
                .map(|v| v as f64),
            DeValue::Float(f) => f.as_str().replace('_', "").parse::<f64>().ok(),
            _ => {
                self.wrong_type(sink, "a number");
                return None;
            }
        };
        match parsed {
            Some(v) if v.is_finite() => Some(v),
            Some(v) => {
                self.error(sink, format!("must be a finite number, got {v}"));
                None
            }
            None => {
                self.error(sink, "not a representable number");
                None
            }
        }
    }

    /// A finite number > 0.
    pub(crate) fn positive(&self, sink: &mut Sink<'_>) -> Option<f64> {
        let v = self.number(sink)?;
        if v <= 0.0 {
            self.error(sink, format!("must be > 0, got {v}"));
            return None;
        }
        Some(v)
    }

    /// A finite number in `[0, 1]`.
    pub(crate) fn unit_interval(&self, sink: &mut Sink<'_>) -> Option<f64> {
        let v = self.number(sink)?;
        if !(0.0..=1.0).contains(&v) {
            self.error(sink, format!("must be in [0, 1], got {v}"));
            return None;
        }
        Some(v)
    }

    pub(crate) fn array(&self, sink: &mut Sink<'_>) -> Option<Vec<Node<'t, 'i>>> {
        let Some(items) = self.value.get_ref().as_array() else {
            self.wrong_type(sink, "an array");
            return None;
        };
        Some(
            items
                .iter()
                .enumerate()
                .map(|(i, value)| Node {
                    value,
                    path: format!("{}[{i}]", self.path),
                })
                .collect(),
        )
    }

    /// Three finite numbers.
    pub(crate) fn vector3(&self, sink: &mut Sink<'_>) -> Option<Vector3<f64>> {
        let items = self.array(sink)?;
        if items.len() != 3 {
            self.error(
                sink,
                format!("expected 3 numbers [x, y, z], found {}", items.len()),
            );
            return None;
        }
        let [x, y, z] = [&items[0], &items[1], &items[2]].map(|n| n.number(sink));
        Some(Vector3::new(x?, y?, z?))
    }

    pub(crate) fn point3(&self, sink: &mut Sink<'_>) -> Option<Point3<f64>> {
        self.vector3(sink).map(Point3::from)
    }

    /// A non-zero vector, normalised.
    pub(crate) fn direction(&self, sink: &mut Sink<'_>) -> Option<Unit<Vector3<f64>>> {
        let v = self.vector3(sink)?;
        let direction = Unit::try_new(v, MIN_DIRECTION_NORM);
        if direction.is_none() {
            self.error(sink, "must be a non-zero direction vector");
        }
        direction
    }

    /// One of a fixed set of strings.
    pub(crate) fn one_of<T: Copy>(&self, sink: &mut Sink<'_>, options: &[(&str, T)]) -> Option<T> {
        let s = self.string(sink)?;
        let found = options.iter().find(|(name, _)| *name == s).map(|(_, v)| *v);
        if found.is_none() {
            let names: Vec<_> = options
                .iter()
                .map(|(name, _)| format!("`{name}`"))
                .collect();
            self.error(
                sink,
                format!("expected one of {}, got `{s}`", names.join(", ")),
            );
        }
        found
    }

    /// A rigid transform written `{ translation_mm = [x, y, z], rotation_deg = [rx, ry, rz] }`,
    /// both optional (zero), rotation `R = Rz(rz) · Ry(ry) · Rx(rx)`.
    pub(crate) fn pose(&self, sink: &mut Sink<'_>) -> Option<Isometry3<f64>> {
        let mut table = self.table(sink)?;
        let translation = table.optional("translation_mm").map(|n| n.vector3(sink));
        let rotation = table.optional("rotation_deg").map(|n| n.vector3(sink));
        table.finish(sink);
        let translation = translation.unwrap_or(Some(Vector3::zeros()))?;
        let rotation = rotation.unwrap_or(Some(Vector3::zeros()))?;
        Some(pose_from_euler_deg(translation, rotation))
    }

    pub(crate) fn table(&self, sink: &mut Sink<'_>) -> Option<Table<'t, 'i>> {
        let table = self.as_table();
        if table.is_none() {
            self.wrong_type(sink, "a table");
        }
        table
    }

    /// The value as a table, if it is one (no diagnostic otherwise).
    pub(crate) fn as_table(&self) -> Option<Table<'t, 'i>> {
        let entries = self.value.get_ref().as_table()?;
        Some(Table {
            entries,
            span: self.span(),
            path: self.path.clone(),
            known: Vec::new(),
        })
    }
}

/// `translation_mm` and `rotation_deg = [rx, ry, rz]` as an isometry with `R = Rz · Ry · Rx`
/// (rotate about the fixed x axis first, then y, then z).
pub fn pose_from_euler_deg(
    translation_mm: Vector3<f64>,
    rotation_deg: Vector3<f64>,
) -> Isometry3<f64> {
    let r = rotation_deg.map(f64::to_radians);
    // nalgebra's from_euler_angles(roll, pitch, yaw) is Rz(yaw) · Ry(pitch) · Rx(roll).
    let rotation = Rotation3::from_euler_angles(r.x, r.y, r.z);
    Isometry3::from_parts(
        Translation3::from(translation_mm),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// A table being read; see the module documentation.
pub(crate) struct Table<'t, 'i> {
    entries: &'t DeTable<'i>,
    span: Range<usize>,
    pub(crate) path: String,
    known: Vec<&'static str>,
}

impl<'t, 'i> Table<'t, 'i> {
    /// The whole document as a table.
    pub(crate) fn root(document: &'t Spanned<DeTable<'i>>) -> Self {
        Table {
            entries: document.get_ref(),
            span: document.span(),
            path: String::new(),
            known: Vec::new(),
        }
    }

    pub(crate) fn span(&self) -> Range<usize> {
        self.span.clone()
    }

    fn child_path(&self, key: &str) -> String {
        if self.path.is_empty() {
            key.to_owned()
        } else {
            format!("{}.{key}", self.path)
        }
    }

    /// The value at `key`, if present; marks `key` as known.
    pub(crate) fn optional(&mut self, key: &'static str) -> Option<Node<'t, 'i>> {
        self.known.push(key);
        self.entries.get(key).map(|value| Node {
            value,
            path: self.child_path(key),
        })
    }

    /// The value at `key`; reports it missing otherwise.
    pub(crate) fn required(
        &mut self,
        sink: &mut Sink<'_>,
        key: &'static str,
    ) -> Option<Node<'t, 'i>> {
        let node = self.optional(key);
        // `edge = 50` for `edge_mm` is reported once, by `finish`, as a missing unit suffix.
        let written_without_unit = UNIT_SUFFIXES
            .iter()
            .find_map(|(suffix, _)| key.strip_suffix(suffix))
            .is_some_and(|stem| self.entries.get(stem).is_some());
        if node.is_none() && !written_without_unit {
            sink.error(&self.span, &self.path, format!("missing key `{key}`"));
        }
        node
    }

    /// Reports every key that was not asked for.
    pub(crate) fn finish(self, sink: &mut Sink<'_>) {
        for (key, _) in self.entries.iter() {
            let name = key.get_ref().as_ref();
            if !self.known.contains(&name) {
                sink.error(
                    &key.span(),
                    &self.child_path(name),
                    unknown_key_message(name, &self.known),
                );
            }
        }
    }
}

fn unknown_key_message(key: &str, known: &[&str]) -> String {
    for (suffix, unit) in UNIT_SUFFIXES {
        let suffixed = format!("{key}{suffix}");
        if known.contains(&suffixed.as_str()) {
            return format!(
                "unknown key `{key}`: missing unit suffix, did you mean `{suffixed}` ({unit})?"
            );
        }
    }
    if let Some((stem, wrong)) = key.rsplit_once('_') {
        for (suffix, unit) in UNIT_SUFFIXES {
            let suffixed = format!("{stem}{suffix}");
            if known.contains(&suffixed.as_str()) {
                return format!(
                    "unknown key `{key}`: unit `{wrong}` is not accepted, write `{suffixed}` ({unit})"
                );
            }
        }
    }
    let closest = known
        .iter()
        .map(|k| (edit_distance(key, k), *k))
        .filter(|&(d, _)| d <= 2)
        .min();
    match closest {
        Some((_, k)) => format!("unknown key `{key}`, did you mean `{k}`?"),
        None => {
            let mut expected: Vec<_> = known.iter().map(|k| format!("`{k}`")).collect();
            expected.dedup();
            format!(
                "unknown key `{key}`, expected one of {}",
                expected.join(", ")
            )
        }
    }
}

/// Levenshtein distance, for spelling suggestions.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let substitution = diagonal + usize::from(ca != cb);
            diagonal = row[j + 1];
            row[j + 1] = substitution.min(row[j] + 1).min(diagonal + 1);
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_key_suggests_missing_unit_suffix() {
        let message = unknown_key_message("edge", &["family", "id", "edge_mm"]);
        assert!(message.contains("missing unit suffix"), "{message}");
        assert!(message.contains("`edge_mm`"), "{message}");
    }

    #[test]
    fn unknown_key_rejects_other_units() {
        let message = unknown_key_message("edge_cm", &["edge_mm"]);
        assert!(
            message.contains("`edge_mm`") && message.contains("`cm`"),
            "{message}"
        );
    }

    #[test]
    fn unknown_key_suggests_near_spelling() {
        let message = unknown_key_message("color", &["name", "colour"]);
        assert!(message.contains("did you mean `colour`"), "{message}");
    }

    #[test]
    fn edit_distance_counts_single_edits() {
        assert_eq!(edit_distance("color", "colour"), 1);
        assert_eq!(edit_distance("", "abc"), 3);
        assert_eq!(edit_distance("kitten", "sitting"), 3);
    }

    #[test]
    fn euler_convention_is_rz_ry_rx() {
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), 10f64.to_radians());
        let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), 20f64.to_radians());
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians());
        let expected = rz * ry * rx;
        let pose = pose_from_euler_deg(Vector3::new(1.0, 2.0, 3.0), Vector3::new(10.0, 20.0, 30.0));
        let angle = pose
            .rotation
            .to_rotation_matrix()
            .rotation_to(&expected)
            .angle();
        assert!(angle < 1e-12, "{angle}");
        assert_eq!(pose.translation.vector, Vector3::new(1.0, 2.0, 3.0));
    }
}
