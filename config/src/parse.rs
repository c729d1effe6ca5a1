//! From TOML text to a validated [`Application`]: schema, cross-references, geometry checks,
//! path resolution and mesh loading.
//!
//! Every section is read even after an error in an earlier one, so all problems are reported.
//! Invalid entries are left out of the partial application, which is returned only when no
//! diagnostic was recorded. The schema is documented in `config/README.md`.

use std::ops::Range;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Point3};
use toml::de::DeTable;

use crate::diagnostic::{ConfigError, Sink};
use crate::dictionary::CustomDictionary;
use crate::family::MarkerFamily;
use crate::landmarks_file::{self, LandmarksFileError};
use crate::mesh::{self, Convention};
use crate::reader::{Node, Table};
use crate::schema::{
    Application, BodyKind, BodyMarker, Capture, CharucoBoard, Colour, Cylinder, Hole, IncisionLine,
    Landmark, Marker, Material, Model, NudgeLimits, OpenIgtlink, RigidBody, SCHEMA_VERSION, Shaft,
    Tip, TipCalibration, Tool, TrackingPolicy, Trajectory, WearerPermissions,
};

/// Registration landmarks whose RMS distance from their best-fit line is below this are
/// rejected as collinear: the rotation about that line would be undetermined.
const MIN_OFF_LINE_SPREAD_MM: f64 = 1.0;

/// Segments (trajectory entry→exit, incision polyline) shorter than this are rejected.
const MIN_SEGMENT_MM: f64 = 0.1;

const CONVENTIONS: [(&str, Convention); 2] = [("LPS", Convention::Lps), ("RAS", Convention::Ras)];

const WHITE: Colour = Colour {
    r: 255,
    g: 255,
    b: 255,
};

/// Parses, validates and loads everything `text` (read from `origin`) describes.
pub(crate) fn parse(text: &str, origin: &Path) -> Result<Application, ConfigError> {
    let mut sink = Sink::new(origin, text);
    let (document, syntax_errors) = DeTable::parse_recoverable(text);
    if !syntax_errors.is_empty() {
        for error in syntax_errors {
            sink.error(&error.span().unwrap_or(0..0), "", error.message().trim());
        }
        return sink.finish().map(|()| unreachable_application(origin));
    }
    let base_dir = origin.parent().map(Path::to_owned).unwrap_or_default();
    let mut builder = Builder {
        sink,
        base_dir,
        coordinates: Convention::Lps,
    };
    let application = builder.application(Table::root(&document), origin);
    builder.sink.finish()?;
    Ok(application)
}

/// Only reached if syntax errors produced no diagnostics, which `finish` rules out; an empty
/// application keeps this path free of panics.
fn unreachable_application(origin: &Path) -> Application {
    Application {
        source: origin.to_owned(),
        name: String::new(),
        description: None,
        coordinates: Convention::Lps,
        markers: Vec::new(),
        dictionaries: Vec::new(),
        bodies: Vec::new(),
        tools: Vec::new(),
        models: Vec::new(),
        landmarks: Vec::new(),
        trajectories: Vec::new(),
        incisions: Vec::new(),
        capture: Capture::default(),
        camera_calibration_board: None,
        wearer: WearerPermissions::default(),
        nudge_limits: NudgeLimits::default(),
        openigtlink: OpenIgtlink::default(),
    }
}

struct Builder<'s> {
    sink: Sink<'s>,
    base_dir: PathBuf,
    /// Convention of image-space coordinates written in the file.
    coordinates: Convention,
}

/// Names seen so far in one collection, to reject duplicates.
struct Names {
    what: &'static str,
    seen: Vec<(String, Range<usize>)>,
}

impl Names {
    fn new(what: &'static str) -> Self {
        Names {
            what,
            seen: Vec::new(),
        }
    }

    /// Records `name`; false (with a diagnostic) if it was already used.
    fn insert(&mut self, sink: &mut Sink<'_>, node: &Node<'_, '_>, name: &str) -> bool {
        if let Some((_, first)) = self.seen.iter().find(|(n, _)| n == name) {
            let line = sink.line_of(first);
            sink.error(
                &node.span(),
                &node.path,
                format!(
                    "duplicate {} name `{name}` (first defined on line {line})",
                    self.what
                ),
            );
            return false;
        }
        self.seen.push((name.to_owned(), node.span()));
        true
    }
}

/// Reads an optional array of tables, calling `each` on every table.
fn for_each_table<'t, 'i>(
    sink: &mut Sink<'_>,
    node: Option<Node<'t, 'i>>,
    mut each: impl FnMut(&mut Sink<'_>, Table<'t, 'i>),
) {
    let Some(items) = node.and_then(|n| n.array(sink)) else {
        return;
    };
    for item in items {
        if let Some(table) = item.table(sink) {
            each(sink, table);
        }
    }
}

impl Builder<'_> {
    fn application(&mut self, mut root: Table<'_, '_>, origin: &Path) -> Application {
        let mut application = unreachable_application(origin);
        let sink = &mut self.sink;
        let schema = root.required(sink, "schema");
        if let Some(schema) = schema {
            match schema.integer(sink) {
                Some(SCHEMA_VERSION) | None => {}
                Some(other) => {
                    sink.error(
                        &schema.span(),
                        &schema.path,
                        format!(
                            "unsupported schema version {other}; this program reads schema = {SCHEMA_VERSION}"
                        ),
                    );
                    // Keys mean different things in other versions: stop here.
                    return application;
                }
            }
        }
        if let Some(name) = root.required(sink, "name").and_then(|n| n.name(sink)) {
            application.name = name.to_owned();
        }
        application.description = root
            .optional("description")
            .and_then(|n| n.string(sink))
            .map(str::to_owned);
        if let Some(c) = root
            .required(sink, "coordinates")
            .and_then(|n| n.one_of(sink, &CONVENTIONS))
        {
            self.coordinates = c;
        }
        application.coordinates = self.coordinates;

        application.dictionaries = self.dictionaries(root.optional("dictionaries"));
        let (markers, invalid_markers) =
            self.markers(root.optional("markers"), &application.dictionaries);
        application.markers = markers;
        let (bodies, on_boards, invalid_bodies) = self.bodies(
            root.optional("bodies"),
            &application.markers,
            &invalid_markers,
            &application.dictionaries,
        );
        application.bodies = bodies;
        application.markers.extend(on_boards);
        application.tools =
            self.tools(root.optional("tools"), &application.bodies, &invalid_bodies);
        application.models = self.models(root.optional("models"));
        application.landmarks = self.landmarks(root.optional("landmarks"));
        application.trajectories = self.trajectories(root.optional("trajectories"));
        application.incisions = self.incisions(root.optional("incisions"));
        application.capture = self.capture(root.optional("capture"));
        application.wearer = self.wearer(root.optional("wearer"));
        application.nudge_limits = self.nudge_limits(root.optional("nudge"));
        application.openigtlink = self.openigtlink(
            root.optional("openigtlink"),
            &application.bodies,
            &application.tools,
        );
        application.camera_calibration_board =
            self.charuco_board(root.optional("camera_calibration_board"));
        root.finish(&mut self.sink);
        application
    }

    /// The custom dictionaries, each read from OpenCV's dictionary file (`file`, relative to
    /// this file's directory) and named for the markers (`name`, not a predefined family's).
    fn dictionaries(&mut self, node: Option<Node<'_, '_>>) -> Vec<CustomDictionary> {
        let mut dictionaries: Vec<CustomDictionary> = Vec::new();
        let mut names = Names::new("dictionary");
        let base_dir = self.base_dir.clone();
        for_each_table(&mut self.sink, node, |sink, mut table| {
            let name_node = table.required(sink, "name");
            let name = name_node.as_ref().and_then(|n| n.name(sink));
            let file = table.required(sink, "file");
            table.finish(sink);
            let (Some(name_node), Some(name), Some(file)) = (name_node, name, file) else {
                return;
            };
            if MarkerFamily::from_config_name(name).is_some() {
                sink.error(
                    &name_node.span(),
                    &name_node.path,
                    format!(
                        "`{name}` is a predefined family; give the lab's dictionary its own name"
                    ),
                );
                return;
            }
            if !names.insert(sink, &name_node, name) {
                return;
            }
            let Some(relative) = file.name(sink) else {
                return;
            };
            let resolved = base_dir.join(relative);
            let text = match std::fs::read_to_string(&resolved) {
                Ok(text) => text,
                Err(e) => {
                    sink.error(
                        &file.span(),
                        &file.path,
                        format!("cannot read dictionary file {}: {e}", resolved.display()),
                    );
                    return;
                }
            };
            match CustomDictionary::from_opencv_yaml(name, &text) {
                Ok(dictionary) => {
                    if let Some(twin) = dictionaries
                        .iter()
                        .find(|d| d.family() == dictionary.family())
                    {
                        sink.error(
                            &file.span(),
                            &file.path,
                            format!(
                                "{} has the same codes as dictionary `{}`",
                                resolved.display(),
                                twin.name
                            ),
                        );
                        return;
                    }
                    dictionaries.push(dictionary);
                }
                Err(e) => sink.error(
                    &file.span(),
                    &file.path,
                    format!("dictionary file {}: {e}", resolved.display()),
                ),
            }
        });
        dictionaries
    }

    /// The valid markers, and the names of those that were rejected (references to them are not
    /// reported again).
    fn markers(
        &mut self,
        node: Option<Node<'_, '_>>,
        dictionaries: &[CustomDictionary],
    ) -> (Vec<Marker>, Vec<String>) {
        let mut markers: Vec<(Marker, Range<usize>)> = Vec::new();
        let mut invalid = Vec::new();
        let mut names = Names::new("marker");
        let families = family_options(dictionaries);
        let family_options: Vec<(&str, MarkerFamily)> =
            families.iter().map(|(n, f)| (n.as_str(), *f)).collect();
        for_each_table(&mut self.sink, node, |sink, mut table| {
            let name_node = table.required(sink, "name");
            let name = name_node.as_ref().and_then(|n| n.name(sink));
            let family = table
                .required(sink, "family")
                .and_then(|n| n.one_of(sink, &family_options));
            let id_node = table.required(sink, "id");
            let id = id_node.as_ref().and_then(|n| n.integer(sink));
            let edge_mm = table.required(sink, "edge_mm").and_then(|n| {
                n.positive(sink)
                    .and_then(|v| plausible_edge_mm(sink, &n, v))
            });
            table.finish(sink);
            let unique = match (&name_node, name) {
                (Some(node), Some(name)) => names.insert(sink, node, name),
                _ => false,
            };
            invalid.extend(name.map(str::to_owned));
            // Checked whatever else in the table is wrong, so one pass reports both.
            let id = match (family, &id_node, id) {
                (Some(family), Some(id_node), Some(id)) => {
                    let in_dictionary = u32::try_from(id).ok().filter(|_| family.contains(id));
                    if in_dictionary.is_none() {
                        sink.error(
                            &id_node.span(),
                            &id_node.path,
                            format!(
                                "id {id} is outside dictionary {family} (valid ids 0..={})",
                                family.marker_count() - 1
                            ),
                        );
                    }
                    in_dictionary
                }
                _ => None,
            };
            let (Some(name), Some(family), Some(id_node), Some(id), Some(edge_mm)) =
                (name, family, id_node, id, edge_mm)
            else {
                return;
            };
            if let Some((twin, span)) = markers
                .iter()
                .find(|(m, _)| m.family.code_set() == family.code_set() && m.id == id)
            {
                let line = sink.line_of(span);
                sink.error(
                    &id_node.span(),
                    &id_node.path,
                    format!(
                        "{family} id {id} is the same printed marker as `{}` ({} id {id}, line {line}); \
                         every marker must be unique",
                        twin.name, twin.family
                    ),
                );
                return;
            }
            if unique {
                let marker = Marker {
                    name: name.to_owned(),
                    family,
                    id,
                    edge_mm,
                };
                markers.push((marker, id_node.span()));
                invalid.pop();
            }
        });
        (markers.into_iter().map(|(m, _)| m).collect(), invalid)
    }

    /// The valid bodies, and the names of those that were rejected.
    /// The valid bodies, the markers their boards add, and the names of the bodies that were
    /// rejected.
    fn bodies(
        &mut self,
        node: Option<Node<'_, '_>>,
        markers: &[Marker],
        invalid_markers: &[String],
        dictionaries: &[CustomDictionary],
    ) -> (Vec<RigidBody>, Vec<Marker>, Vec<String>) {
        const KINDS: [(&str, &str); 5] = [
            ("tool", "tool"),
            ("pointer", "pointer"),
            ("patient_reference", "patient_reference"),
            ("calibrator", "calibrator"),
            ("static_reference", "static_reference"),
        ];
        let mut bodies = Vec::new();
        let mut invalid = Vec::new();
        let mut names = Names::new("body");
        let mut on_boards: Vec<Marker> = Vec::new();
        let families = family_options(dictionaries);
        // Which body each marker is on, with the span of the reference.
        let mut mounted: Vec<(String, String, Range<usize>)> = Vec::new();
        for_each_table(&mut self.sink, node, |sink, mut table| {
            let name_node = table.required(sink, "name");
            let name = name_node.as_ref().and_then(|n| n.name(sink));
            let kind = table
                .required(sink, "kind")
                .and_then(|n| n.one_of(sink, &KINDS));
            let tracking = table
                .required(sink, "tracking")
                .and_then(|n| tracking_policy(sink, &n));
            let board = table.optional("board");
            let marker_nodes = match (table.optional("markers"), &board) {
                (Some(n), None) => n.array(sink).inspect(|items| {
                    if items.is_empty() {
                        sink.error(&n.span(), &n.path, "a body needs at least one marker");
                    }
                }),
                (Some(n), Some(_)) => {
                    sink.error(
                        &n.span(),
                        &n.path,
                        "give either `markers` or `board`, not both",
                    );
                    None
                }
                (None, Some(_)) => None,
                (None, None) => {
                    sink.error(
                        &table.span(),
                        &table.path,
                        "missing key `markers` (or a `board` that lays them out)",
                    );
                    None
                }
            };
            let holes = kind_specific(sink, table.optional("holes"), kind, "calibrator");
            let divot = kind_specific(
                sink,
                table.optional("body_from_divot"),
                kind,
                "static_reference",
            );
            let cylinder =
                kind_specific(sink, table.optional("cylinder"), kind, "static_reference");
            let body_span = table.span();
            let body_path = table.path.clone();
            table.finish(sink);

            let body_name = name.unwrap_or_default();
            invalid.push(body_name.to_owned());
            let mut body_markers = Vec::new();
            if let Some(board) = board {
                for (marker, body_from_marker) in
                    board_markers(sink, &board, body_name, &families).unwrap_or_default()
                {
                    let twin = markers.iter().chain(&on_boards).find(|m| {
                        m.family.code_set() == marker.family.code_set() && m.id == marker.id
                    });
                    if let Some(twin) = twin {
                        sink.error(
                            &board.span(),
                            &board.path,
                            format!(
                                "the board's id {} is the same printed marker as `{}`; every marker must be unique",
                                marker.id, twin.name
                            ),
                        );
                        break;
                    }
                    on_boards.push(marker.clone());
                    body_markers.push(BodyMarker {
                        marker,
                        body_from_marker,
                    });
                }
            }
            for item in marker_nodes.unwrap_or_default() {
                let Some(mut entry) = item.table(sink) else {
                    continue;
                };
                let reference = entry.required(sink, "marker");
                let pose = entry
                    .required(sink, "body_from_marker")
                    .and_then(|n| n.pose(sink));
                entry.finish(sink);
                let Some(reference) = reference else { continue };
                let Some(marker_name) = reference.name(sink) else {
                    continue;
                };
                let Some(marker) = markers.iter().find(|m| m.name == marker_name) else {
                    if invalid_markers.iter().any(|m| m == marker_name) {
                        continue;
                    }
                    let defined: Vec<_> = markers.iter().map(|m| format!("`{}`", m.name)).collect();
                    sink.error(
                        &reference.span(),
                        &reference.path,
                        format!(
                            "undefined marker `{marker_name}` (defined markers: {})",
                            if defined.is_empty() {
                                "none".to_owned()
                            } else {
                                defined.join(", ")
                            }
                        ),
                    );
                    continue;
                };
                if let Some((_, other_body, span)) =
                    mounted.iter().find(|(m, _, _)| m == marker_name)
                {
                    let line = sink.line_of(span);
                    sink.error(
                        &reference.span(),
                        &reference.path,
                        format!(
                            "marker `{marker_name}` ({} id {}) is already on body `{other_body}` (line {line}); \
                             a marker can be on one body only",
                            marker.family, marker.id
                        ),
                    );
                    continue;
                }
                mounted.push((
                    marker_name.to_owned(),
                    body_name.to_owned(),
                    reference.span(),
                ));
                if let Some(body_from_marker) = pose {
                    body_markers.push(BodyMarker {
                        marker: marker.clone(),
                        body_from_marker,
                    });
                }
            }

            let kind = match kind {
                Some("calibrator") => {
                    let Some(holes) = holes else {
                        sink.error(
                            &body_span,
                            &body_path,
                            "missing key `holes` (required for kind = \"calibrator\")",
                        );
                        return;
                    };
                    calibrator_holes(sink, &holes).map(|holes| BodyKind::Calibrator { holes })
                }
                Some("static_reference") => {
                    if divot.is_none() && cylinder.is_none() {
                        sink.error(
                            &body_span,
                            &body_path,
                            "a static_reference needs `body_from_divot`, `cylinder` or both",
                        );
                        return;
                    }
                    let body_from_divot = divot.map(|n| n.pose(sink));
                    let cylinder = cylinder.map(|n| read_cylinder(sink, &n));
                    match (body_from_divot, cylinder) {
                        (Some(None), _) | (_, Some(None)) => None,
                        (d, c) => Some(BodyKind::StaticReference {
                            body_from_divot: d.flatten(),
                            cylinder: c.flatten(),
                        }),
                    }
                }
                Some("tool") => Some(BodyKind::Tool),
                Some("pointer") => Some(BodyKind::Pointer),
                Some("patient_reference") => Some(BodyKind::PatientReference),
                _ => None,
            };
            let unique = match (&name_node, name) {
                (Some(node), Some(name)) => names.insert(sink, node, name),
                _ => false,
            };
            if let (true, Some(name), Some(kind), Some(tracking)) = (unique, name, kind, tracking) {
                bodies.push(RigidBody {
                    name: name.to_owned(),
                    kind,
                    tracking,
                    markers: body_markers,
                });
                invalid.pop();
            }
        });
        (bodies, on_boards, invalid)
    }

    fn tools(
        &mut self,
        node: Option<Node<'_, '_>>,
        bodies: &[RigidBody],
        invalid_bodies: &[String],
    ) -> Vec<Tool> {
        const TIP_METHODS: [(&str, &str); 3] = [
            ("pivot", "pivot"),
            ("calibrator", "calibrator"),
            ("marker_to_marker", "marker_to_marker"),
        ];
        let mut tools = Vec::new();
        let mut names = Names::new("tool");
        let mut used_bodies: Vec<(String, Range<usize>)> = Vec::new();
        for_each_table(&mut self.sink, node, |sink, mut table| {
            let name_node = table.required(sink, "name");
            let name = name_node.as_ref().and_then(|n| n.name(sink));
            let body_node = table.required(sink, "body");
            let tip_mm = table.optional("tip_mm");
            let tip_method_node = table.optional("tip_calibration");
            let calibrator_node = table.optional("calibrator");
            let reference_node = table.optional("reference");
            let pivot_reference_node = table.optional("pivot_reference");
            let shaft_direction = table.optional("shaft_direction");
            let shaft_calibration = table.optional("shaft_calibration");
            let tolerance_node = table.optional("verification_tolerance_mm");
            let (span, path) = (table.span(), table.path.clone());
            table.finish(sink);

            let body = body_node.as_ref().and_then(|n| {
                let body_name = n.name(sink)?;
                let body = find_body(
                    sink,
                    n,
                    bodies,
                    invalid_bodies,
                    body_name,
                    &["tool", "pointer"],
                )?;
                if let Some((_, first)) = used_bodies.iter().find(|(b, _)| b == body_name) {
                    let line = sink.line_of(first);
                    sink.error(
                        &n.span(),
                        &n.path,
                        format!("body `{body_name}` already has a tool (line {line})"),
                    );
                    return None;
                }
                used_bodies.push((body_name.to_owned(), n.span()));
                Some(body.name.clone())
            });

            let tip_method = tip_method_node
                .as_ref()
                .and_then(|n| n.one_of(sink, &TIP_METHODS));
            // Without `tip_calibration`, `calibrator` and `reference` are misplaced too.
            let selector = if tip_method_node.is_none() {
                Some("")
            } else {
                tip_method
            };
            let calibrator = kind_specific_value(
                sink,
                calibrator_node,
                selector,
                "calibrator",
                "tip_calibration",
            );
            let reference = kind_specific_value(
                sink,
                reference_node,
                selector,
                "marker_to_marker",
                "tip_calibration",
            );
            let pivot_reference = kind_specific_value(
                sink,
                pivot_reference_node,
                selector,
                "pivot",
                "tip_calibration",
            );
            let tip = match (tip_mm, &tip_method_node) {
                (Some(point), None) => point
                    .point3(sink)
                    .map(|tip_in_body_mm| Tip::Design { tip_in_body_mm }),
                (None, Some(_)) => match tip_method {
                    // The divot's body, when named: the pivot is solved relative to it.
                    Some("pivot") => match pivot_reference {
                        None => Some(Tip::Calibrate(TipCalibration::Pivot { reference: None })),
                        Some(n) => n
                            .name(sink)
                            .and_then(|name| {
                                find_body(
                                    sink,
                                    &n,
                                    bodies,
                                    invalid_bodies,
                                    name,
                                    &["static_reference", "patient_reference"],
                                )
                            })
                            .map(|b| {
                                Tip::Calibrate(TipCalibration::Pivot {
                                    reference: Some(b.name.clone()),
                                })
                            }),
                    },
                    Some("calibrator") => {
                        required_reference(sink, calibrator, &span, &path, "calibrator")
                            .and_then(|n| {
                                let name = n.name(sink)?;
                                find_body(sink, &n, bodies, invalid_bodies, name, &["calibrator"])
                            })
                            .map(|b| {
                                Tip::Calibrate(TipCalibration::Calibrator {
                                    calibrator: b.name.clone(),
                                })
                            })
                    }
                    Some(_) => required_reference(sink, reference, &span, &path, "reference")
                        .and_then(|n| {
                            let name = n.name(sink)?;
                            find_body(
                                sink,
                                &n,
                                bodies,
                                invalid_bodies,
                                name,
                                &["static_reference"],
                            )
                        })
                        .map(|b| {
                            Tip::Calibrate(TipCalibration::MarkerToMarker {
                                reference: b.name.clone(),
                            })
                        }),
                    None => None,
                },
                (Some(point), Some(_)) => {
                    sink.error(
                        &point.span(),
                        &point.path,
                        "give either `tip_mm` (known by design) or `tip_calibration`, not both",
                    );
                    None
                }
                (None, None) => {
                    sink.error(
                        &span,
                        &path,
                        "missing tip: give `tip_mm` (known by design) or `tip_calibration` \
                         (`pivot`, `calibrator` or `marker_to_marker`)",
                    );
                    None
                }
            };
            let shaft = match (shaft_direction, shaft_calibration) {
                (Some(d), None) => d
                    .direction(sink)
                    .map(|direction_in_body| Shaft::Design { direction_in_body }),
                (None, Some(m)) => m.one_of(sink, &[("spin", ())]).map(|()| Shaft::Spin),
                (None, None) => Some(Shaft::Unknown),
                (Some(d), Some(_)) => {
                    sink.error(
                        &d.span(),
                        &d.path,
                        "give either `shaft_direction` (known by design) or `shaft_calibration`, not both",
                    );
                    None
                }
            };
            // Absent: the server's default; present: must be a positive length.
            let tolerance = match &tolerance_node {
                None => Some(None),
                Some(n) => n.positive(sink).map(Some),
            };
            let unique = match (&name_node, name) {
                (Some(node), Some(name)) => names.insert(sink, node, name),
                _ => false,
            };
            if let (true, Some(name), Some(body), Some(tip), Some(shaft), Some(tolerance)) =
                (unique, name, body, tip, shaft, tolerance)
            {
                tools.push(Tool {
                    name: name.to_owned(),
                    body,
                    tip,
                    shaft,
                    verification_tolerance_mm: tolerance,
                });
            }
        });
        tools
    }

    fn models(&mut self, node: Option<Node<'_, '_>>) -> Vec<Model> {
        const MATERIALS: [(&str, Material); 3] = [
            ("opaque", Material::Opaque),
            ("transparent", Material::Transparent),
            ("unlit", Material::Unlit),
        ];
        let mut models = Vec::new();
        let mut names = Names::new("model");
        let base_dir = self.base_dir.clone();
        for_each_table(&mut self.sink, node, |sink, mut table| {
            let name_node = table.required(sink, "name");
            let name = name_node.as_ref().and_then(|n| n.name(sink));
            let file_node = table.required(sink, "file");
            let convention = table
                .required(sink, "convention")
                .and_then(|n| n.one_of(sink, &CONVENTIONS));
            let colour = optional_or(sink, table.optional("colour"), WHITE, colour);
            let opacity = optional_or(sink, table.optional("opacity"), 1.0, |s, n| {
                n.unit_interval(s)
            });
            let material = optional_or(
                sink,
                table.optional("material"),
                Material::Opaque,
                |s, n| n.one_of(s, &MATERIALS),
            );
            let visible = optional_or(sink, table.optional("visible"), true, |s, n| n.boolean(s));
            table.finish(sink);

            let file = file_node
                .as_ref()
                .and_then(|n| Some(base_dir.join(n.name(sink)?)));
            let mesh = match (&file_node, &file) {
                (Some(node), Some(file)) => match mesh::load_mesh(file) {
                    Ok(mesh) => plausible_extent(sink, node, mesh),
                    Err(error) => {
                        sink.error(
                            &node.span(),
                            &node.path,
                            format!("cannot load mesh: {error}"),
                        );
                        None
                    }
                },
                _ => None,
            };
            let unique = match (&name_node, name) {
                (Some(node), Some(name)) => names.insert(sink, node, name),
                _ => false,
            };
            if let (
                true,
                Some(name),
                Some(file),
                Some(convention),
                Some(colour),
                Some(opacity),
                Some(material),
                Some(visible),
                Some(mesh),
            ) = (
                unique, name, file, convention, colour, opacity, material, visible, mesh,
            ) {
                models.push(Model {
                    name: name.to_owned(),
                    file,
                    convention,
                    colour,
                    opacity,
                    material,
                    visible,
                    mesh: mesh.to_lps(convention),
                });
            }
        });
        models
    }

    fn landmarks(&mut self, node: Option<Node<'_, '_>>) -> Vec<Landmark> {
        let Some(mut table) = node.and_then(|n| n.table(&mut self.sink)) else {
            return Vec::new();
        };
        let sink = &mut self.sink;
        let points = table.optional("points");
        let file = table.optional("file");
        let register = table.optional("register");
        let (span, path) = (table.span(), table.path.clone());
        table.finish(sink);

        let coordinates = self.coordinates;
        let mut landmarks: Vec<Landmark> = Vec::new();
        let before = sink.error_count();
        match (points, file) {
            (Some(points), None) => {
                let mut names = Names::new("landmark");
                for_each_table(sink, Some(points), |sink, mut point| {
                    let name_node = point.required(sink, "name");
                    let name = name_node.as_ref().and_then(|n| n.name(sink));
                    let position = point
                        .required(sink, "position_mm")
                        .and_then(|n| n.point3(sink));
                    point.finish(sink);
                    let unique = match (&name_node, name) {
                        (Some(node), Some(name)) => names.insert(sink, node, name),
                        _ => false,
                    };
                    if let (true, Some(name), Some(position)) = (unique, name, position) {
                        landmarks.push(Landmark {
                            name: name.to_owned(),
                            position_mm: coordinates.to_lps(position),
                            register: true,
                        });
                    }
                });
            }
            (None, Some(file)) => {
                if let Some(relative) = file.name(sink) {
                    let resolved = self.base_dir.join(relative);
                    match landmarks_file::read(&resolved, self.coordinates) {
                        Ok(read) => landmarks.extend(read.into_iter().map(|l| Landmark {
                            name: l.name,
                            position_mm: l.position_mm,
                            register: true,
                        })),
                        Err(LandmarksFileError::UnsupportedFormat) => sink.error(
                            &file.span(),
                            &file.path,
                            "expected a .csv or .fcsv landmarks file",
                        ),
                        Err(LandmarksFileError::Io(e)) => sink.error(
                            &file.span(),
                            &file.path,
                            format!("cannot read landmarks file {}: {e}", resolved.display()),
                        ),
                        Err(LandmarksFileError::Invalid(diagnostics)) => sink.extend(diagnostics),
                    }
                }
            }
            (Some(points), Some(_)) => {
                sink.error(
                    &points.span(),
                    &points.path,
                    "give either `points` or `file`, not both",
                );
                return landmarks;
            }
            (None, None) => {
                sink.error(&span, &path, "missing landmarks: give `points` or `file`");
                return landmarks;
            }
        }

        if sink.error_count() > before {
            // Some landmarks are missing; the registration subset cannot be judged.
            return landmarks;
        }
        if let Some(register) = register {
            let Some(items) = register.array(sink) else {
                return landmarks;
            };
            for landmark in &mut landmarks {
                landmark.register = false;
            }
            let mut chosen = Names::new("registration landmark");
            for item in items {
                let Some(name) = item.name(sink) else {
                    continue;
                };
                let Some(landmark) = landmarks.iter_mut().find(|l| l.name == name) else {
                    sink.error(
                        &item.span(),
                        &item.path,
                        format!("undefined landmark `{name}`"),
                    );
                    continue;
                };
                if chosen.insert(sink, &item, name) {
                    landmark.register = true;
                }
            }
            check_registration_geometry(sink, &landmarks, &register.span(), &register.path);
        } else {
            check_registration_geometry(sink, &landmarks, &span, &path);
        }
        landmarks
    }

    fn trajectories(&mut self, node: Option<Node<'_, '_>>) -> Vec<Trajectory> {
        let mut trajectories = Vec::new();
        let mut names = Names::new("trajectory");
        let coordinates = self.coordinates;
        for_each_table(&mut self.sink, node, |sink, mut table| {
            let name_node = table.required(sink, "name");
            let name = name_node.as_ref().and_then(|n| n.name(sink));
            let entry = table
                .required(sink, "entry_mm")
                .and_then(|n| n.point3(sink));
            let exit_node = table.required(sink, "exit_mm");
            let exit = exit_node.as_ref().and_then(|n| n.point3(sink));
            let colour = optional_or(sink, table.optional("colour"), WHITE, colour);
            let guide_disks =
                optional_or(sink, table.optional("guide_disks"), Vec::new(), |s, n| {
                    let fractions: Vec<_> =
                        n.array(s)?.iter().map(|f| f.unit_interval(s)).collect();
                    fractions.into_iter().collect()
                });
            table.finish(sink);
            if let (Some(entry), Some(exit), Some(exit_node)) = (entry, exit, &exit_node) {
                let length = (exit - entry).norm();
                if length < MIN_SEGMENT_MM {
                    sink.error(
                        &exit_node.span(),
                        &exit_node.path,
                        format!("exit_mm must differ from entry_mm (length {length:.3} mm)"),
                    );
                    return;
                }
            }
            let unique = match (&name_node, name) {
                (Some(node), Some(name)) => names.insert(sink, node, name),
                _ => false,
            };
            if let (true, Some(name), Some(entry), Some(exit), Some(colour), Some(guide_disks)) =
                (unique, name, entry, exit, colour, guide_disks)
            {
                trajectories.push(Trajectory {
                    name: name.to_owned(),
                    entry_mm: coordinates.to_lps(entry),
                    exit_mm: coordinates.to_lps(exit),
                    colour,
                    guide_disks,
                });
            }
        });
        trajectories
    }

    fn incisions(&mut self, node: Option<Node<'_, '_>>) -> Vec<IncisionLine> {
        let mut incisions = Vec::new();
        let mut names = Names::new("incision");
        let coordinates = self.coordinates;
        for_each_table(&mut self.sink, node, |sink, mut table| {
            let name_node = table.required(sink, "name");
            let name = name_node.as_ref().and_then(|n| n.name(sink));
            let start = table.optional("start_mm");
            let end = table.optional("end_mm");
            let polyline = table.optional("points_mm");
            let colour = optional_or(sink, table.optional("colour"), WHITE, colour);
            let (span, path) = (table.span(), table.path.clone());
            table.finish(sink);
            let points: Option<Vec<(Point3<f64>, Node<'_, '_>)>> = match (start, end, polyline) {
                (Some(start), Some(end), None) => {
                    let points = [start, end].map(|n| n.point3(sink).map(|p| (p, n)));
                    points.into_iter().collect()
                }
                (None, None, Some(polyline)) => polyline.array(sink).and_then(|items| {
                    if items.len() < 2 {
                        sink.error(
                            &polyline.span(),
                            &polyline.path,
                            "an incision polyline needs at least 2 points",
                        );
                    }
                    let points: Vec<_> = items
                        .into_iter()
                        .map(|n| n.point3(sink).map(|p| (p, n)))
                        .collect();
                    points
                        .into_iter()
                        .collect::<Option<Vec<_>>>()
                        .filter(|p| p.len() >= 2)
                }),
                _ => {
                    sink.error(
                        &span,
                        &path,
                        "give either `start_mm` and `end_mm`, or `points_mm`",
                    );
                    None
                }
            };
            let points = points.and_then(|points| {
                let mut ok = true;
                for pair in points.windows(2) {
                    let length = (pair[1].0 - pair[0].0).norm();
                    if length < MIN_SEGMENT_MM {
                        sink.error(
                            &pair[1].1.span(),
                            &pair[1].1.path,
                            format!("repeats the previous point (segment length {length:.3} mm)"),
                        );
                        ok = false;
                    }
                }
                ok.then(|| {
                    points
                        .into_iter()
                        .map(|(p, _)| coordinates.to_lps(p))
                        .collect::<Vec<_>>()
                })
            });
            let unique = match (&name_node, name) {
                (Some(node), Some(name)) => names.insert(sink, node, name),
                _ => false,
            };
            if let (true, Some(name), Some(points_mm), Some(colour)) =
                (unique, name, points, colour)
            {
                incisions.push(IncisionLine {
                    name: name.to_owned(),
                    points_mm,
                    colour,
                });
            }
        });
        incisions
    }

    /// `[wearer]`: what a headset's wearer may command (each key true or false).
    fn wearer(&mut self, node: Option<Node<'_, '_>>) -> WearerPermissions {
        let mut wearer = WearerPermissions::default();
        let Some(mut table) = node.and_then(|n| n.table(&mut self.sink)) else {
            return wearer;
        };
        let sink = &mut self.sink;
        for (key, slot) in [
            ("calibrate", &mut wearer.calibrate),
            ("capture", &mut wearer.capture),
            ("device_steps", &mut wearer.device_steps),
            ("undo_landmark", &mut wearer.undo_landmark),
            ("compute_registration", &mut wearer.compute_registration),
            ("decide_registration", &mut wearer.decide_registration),
        ] {
            if let Some(v) = table.optional(key).and_then(|n| n.boolean(sink)) {
                *slot = v;
            }
        }
        table.finish(sink);
        wearer
    }

    /// `[openigtlink]`: what OpenIGTLink peers get and may propose. Ids must name a body or
    /// tool of the file; frame names are ASCII letters and digits without "To" (PLUS reads
    /// `AToB`).
    fn openigtlink(
        &mut self,
        node: Option<Node<'_, '_>>,
        bodies: &[RigidBody],
        tools: &[Tool],
    ) -> OpenIgtlink {
        let mut out = OpenIgtlink::default();
        let Some(mut table) = node.and_then(|n| n.table(&mut self.sink)) else {
            return out;
        };
        let sink = &mut self.sink;
        let is_body = |id: &str| bodies.iter().any(|b| b.name == id);
        let is_tool = |id: &str| tools.iter().any(|t| t.name == id);
        let frame = |sink: &mut Sink<'_>, node: &Node<'_, '_>| -> Option<String> {
            let name = node.name(sink)?;
            let problem = if !name.chars().all(|c| c.is_ascii_alphanumeric()) {
                Some("a frame name is ASCII letters and digits")
            } else if name.contains("To") {
                Some("a frame name must not contain \"To\" (PLUS reads transform names as AToB)")
            } else {
                None
            };
            match problem {
                Some(problem) => {
                    sink.error(&node.span(), &node.path, problem);
                    None
                }
                None => Some(name.to_owned()),
            }
        };
        if let Some(v) = table
            .optional("accept_proposals")
            .and_then(|n| n.boolean(sink))
        {
            out.accept_proposals = v;
        }
        if let Some(v) = table
            .optional("recording_commands")
            .and_then(|n| n.boolean(sink))
        {
            out.recording_commands = v;
        }
        if let Some(ids) = table.optional("publish").and_then(|n| n.array(sink)) {
            let mut publish = Vec::new();
            for id in &ids {
                let Some(name) = id.name(sink) else { continue };
                if is_body(name) || is_tool(name) {
                    publish.push(name.to_owned());
                } else {
                    sink.error(
                        &id.span(),
                        &id.path,
                        format!("no body or tool `{name}` in this file"),
                    );
                }
            }
            out.publish = Some(publish);
        }
        for (key, id_key, known, slot) in [
            (
                "body_frames",
                "body",
                &is_body as &dyn Fn(&str) -> bool,
                &mut out.body_frames,
            ),
            ("tip_frames", "tool", &is_tool, &mut out.tip_frames),
        ] {
            let Some(entries) = table.optional(key).and_then(|n| n.array(sink)) else {
                continue;
            };
            for entry in &entries {
                let Some(mut t) = entry.table(sink) else {
                    continue;
                };
                let id = t.required(sink, id_key);
                let name = t.required(sink, "frame");
                t.finish(sink);
                let id = id.and_then(|n| {
                    let v = n.name(sink)?;
                    if known(v) {
                        Some(v.to_owned())
                    } else {
                        sink.error(
                            &n.span(),
                            &n.path,
                            format!("no {id_key} `{v}` in this file"),
                        );
                        None
                    }
                });
                let name = name.and_then(|n| frame(sink, &n));
                if let (Some(id), Some(name)) = (id, name) {
                    slot.push((id, name));
                }
            }
        }
        if let Some(n) = table.optional("image_frame") {
            out.image_frame = frame(sink, &n);
        }
        if let Some(n) = table.optional("headset_frame") {
            out.headset_frame = frame(sink, &n);
        }
        table.finish(sink);
        out
    }

    /// `[nudge]`: bounds on manual positioning (positive numbers).
    fn nudge_limits(&mut self, node: Option<Node<'_, '_>>) -> NudgeLimits {
        let mut limits = NudgeLimits::default();
        let Some(mut table) = node.and_then(|n| n.table(&mut self.sink)) else {
            return limits;
        };
        let sink = &mut self.sink;
        for (key, slot) in [
            ("step_mm", &mut limits.step_mm),
            ("step_deg", &mut limits.step_deg),
            ("total_mm", &mut limits.total_mm),
            ("total_deg", &mut limits.total_deg),
        ] {
            if let Some(v) = table.optional(key).and_then(|n| n.positive(sink)) {
                *slot = v;
            }
        }
        table.finish(sink);
        limits
    }

    fn capture(&mut self, node: Option<Node<'_, '_>>) -> Capture {
        let mut capture = Capture::default();
        let Some(mut table) = node.and_then(|n| n.table(&mut self.sink)) else {
            return capture;
        };
        let sink = &mut self.sink;
        for (key, slot) in [
            ("pivot_s", &mut capture.pivot_s),
            ("spin_s", &mut capture.spin_s),
            ("calibrator_s", &mut capture.calibrator_s),
            ("marker_to_marker_s", &mut capture.marker_to_marker_s),
            ("landmark_s", &mut capture.landmark_s),
        ] {
            if let Some(v) = table.optional(key).and_then(|n| n.positive(sink)) {
                *slot = v;
            }
        }
        table.finish(sink);
        capture
    }

    /// `[camera_calibration_board]`: squares, their and the markers' edges, the dictionary.
    fn charuco_board(&mut self, node: Option<Node<'_, '_>>) -> Option<CharucoBoard> {
        let mut table = node.and_then(|n| n.table(&mut self.sink))?;
        let sink = &mut self.sink;
        let families: Vec<(String, MarkerFamily)> = MarkerFamily::all()
            .into_iter()
            .filter(|f| matches!(f, MarkerFamily::Aruco { .. } | MarkerFamily::ArucoOriginal))
            .map(|f| (f.config_name(), f))
            .collect();
        let family_options: Vec<(&str, MarkerFamily)> =
            families.iter().map(|(n, f)| (n.as_str(), *f)).collect();
        let mut squares = |sink: &mut Sink<'_>, key: &'static str| {
            let node = table.required(sink, key)?;
            let value = node.integer(sink)?;
            match u32::try_from(value) {
                Ok(v) if (3..=64).contains(&v) => Some(v),
                _ => {
                    sink.error(
                        &node.span(),
                        &node.path,
                        format!("must be a whole number of squares from 3 to 64, got {value}"),
                    );
                    None
                }
            }
        };
        let squares_x = squares(sink, "squares_x");
        let squares_y = squares(sink, "squares_y");
        let square_mm = table
            .required(sink, "square_mm")
            .and_then(|n| n.positive(sink));
        let marker_node = table.required(sink, "marker_mm");
        let marker_mm = marker_node.as_ref().and_then(|n| n.positive(sink));
        let family_node = table.required(sink, "family");
        let family = family_node
            .as_ref()
            .and_then(|n| n.one_of(sink, &family_options));
        table.finish(sink);
        let (squares_x, squares_y, square_mm, marker_mm, family) =
            (squares_x?, squares_y?, square_mm?, marker_mm?, family?);
        if marker_mm >= square_mm {
            if let Some(node) = &marker_node {
                sink.error(
                    &node.span(),
                    &node.path,
                    format!("a marker must be smaller than its square ({square_mm} mm), got {marker_mm} mm"),
                );
            }
            return None;
        }
        let markers = squares_x * squares_y / 2;
        if markers > family.marker_count() {
            if let Some(node) = &family_node {
                sink.error(
                    &node.span(),
                    &node.path,
                    format!(
                        "a {squares_x}x{squares_y} board needs {markers} markers; {} has {}",
                        family.config_name(),
                        family.marker_count()
                    ),
                );
            }
            return None;
        }
        Some(CharucoBoard {
            squares_x,
            squares_y,
            square_mm,
            marker_mm,
            family,
        })
    }
}

/// `hold`, `drop`, or `{ hold_for_s = 2.0 }`.
fn tracking_policy(sink: &mut Sink<'_>, node: &Node<'_, '_>) -> Option<TrackingPolicy> {
    if let Some(mut table) = node.as_table() {
        let duration = table
            .required(sink, "hold_for_s")
            .and_then(|n| n.positive(sink));
        table.finish(sink);
        return duration.map(|duration_s| TrackingPolicy::HoldFor { duration_s });
    }
    node.one_of(
        sink,
        &[
            ("hold", TrackingPolicy::Hold),
            ("drop", TrackingPolicy::Drop),
        ],
    )
}

/// A key allowed only for one body kind: reported and dropped when the kind differs.
fn kind_specific<'t, 'i>(
    sink: &mut Sink<'_>,
    node: Option<Node<'t, 'i>>,
    kind: Option<&str>,
    allowed: &str,
) -> Option<Node<'t, 'i>> {
    kind_specific_value(sink, node, kind, allowed, "kind")
}

/// A key allowed only when `selector` has the value `allowed`.
fn kind_specific_value<'t, 'i>(
    sink: &mut Sink<'_>,
    node: Option<Node<'t, 'i>>,
    value: Option<&str>,
    allowed: &str,
    selector: &str,
) -> Option<Node<'t, 'i>> {
    let node = node?;
    match value {
        Some(v) if v == allowed => Some(node),
        Some(_) => {
            let key = node.path.rsplit('.').next().unwrap_or_default().to_owned();
            sink.error(
                &node.span(),
                &node.path,
                format!("`{key}` is only allowed with {selector} = \"{allowed}\""),
            );
            None
        }
        // The selector itself is missing or invalid and already reported.
        None => None,
    }
}

fn required_reference<'t, 'i>(
    sink: &mut Sink<'_>,
    node: Option<Node<'t, 'i>>,
    span: &Range<usize>,
    path: &str,
    key: &str,
) -> Option<Node<'t, 'i>> {
    if node.is_none() {
        sink.error(
            span,
            path,
            format!("missing key `{key}` (the body to calibrate with)"),
        );
    }
    node
}

/// The body named `name`, which must be of one of `kinds`. A body that was defined but rejected
/// is not reported again.
fn find_body<'b>(
    sink: &mut Sink<'_>,
    node: &Node<'_, '_>,
    bodies: &'b [RigidBody],
    invalid: &[String],
    name: &str,
    kinds: &[&str],
) -> Option<&'b RigidBody> {
    let Some(body) = bodies.iter().find(|b| b.name == name) else {
        if invalid.iter().any(|b| b == name) {
            return None;
        }
        sink.error(&node.span(), &node.path, format!("undefined body `{name}`"));
        return None;
    };
    if !kinds.contains(&body.kind.name()) {
        sink.error(
            &node.span(),
            &node.path,
            format!(
                "body `{name}` is of kind `{}`, expected {}",
                body.kind.name(),
                kinds
                    .iter()
                    .map(|k| format!("`{k}`"))
                    .collect::<Vec<_>>()
                    .join(" or ")
            ),
        );
        return None;
    }
    Some(body)
}

fn calibrator_holes(sink: &mut Sink<'_>, node: &Node<'_, '_>) -> Option<Vec<Hole>> {
    let items = node.array(sink)?;
    if items.is_empty() {
        sink.error(
            &node.span(),
            &node.path,
            "a calibrator needs at least one hole",
        );
        return None;
    }
    let mut names = Names::new("hole");
    let mut holes = Vec::new();
    let mut ok = true;
    for item in items {
        let Some(mut table) = item.table(sink) else {
            ok = false;
            continue;
        };
        let name_node = table.required(sink, "name");
        let name = name_node.as_ref().and_then(|n| n.name(sink));
        let pose = table
            .required(sink, "body_from_hole")
            .and_then(|n| n.pose(sink));
        let diameter = table
            .required(sink, "diameter_mm")
            .and_then(|n| n.positive(sink));
        table.finish(sink);
        let unique = match (&name_node, name) {
            (Some(node), Some(name)) => names.insert(sink, node, name),
            _ => false,
        };
        match (unique, name, pose, diameter) {
            (true, Some(name), Some(body_from_hole), Some(diameter_mm)) => holes.push(Hole {
                name: name.to_owned(),
                body_from_hole,
                diameter_mm,
            }),
            _ => ok = false,
        }
    }
    ok.then_some(holes)
}

fn read_cylinder(sink: &mut Sink<'_>, node: &Node<'_, '_>) -> Option<Cylinder> {
    let mut table = node.table(sink)?;
    let pose = table
        .required(sink, "body_from_cylinder")
        .and_then(|n| n.pose(sink));
    let diameter = table
        .required(sink, "diameter_mm")
        .and_then(|n| n.positive(sink));
    table.finish(sink);
    Some(Cylinder {
        body_from_cylinder: pose?,
        diameter_mm: diameter?,
    })
}

/// `#rrggbb`.
fn colour(sink: &mut Sink<'_>, node: &Node<'_, '_>) -> Option<Colour> {
    let s = node.string(sink)?;
    let parsed = Colour::from_hex(s);
    if parsed.is_none() {
        sink.error(
            &node.span(),
            &node.path,
            format!("expected a colour \"#rrggbb\", got \"{s}\""),
        );
    }
    parsed
}

/// Reads an optional value with `read`, or `default` when absent; `None` only when invalid.
fn optional_or<'t, 'i, T>(
    sink: &mut Sink<'_>,
    node: Option<Node<'t, 'i>>,
    default: T,
    read: impl FnOnce(&mut Sink<'_>, &Node<'t, 'i>) -> Option<T>,
) -> Option<T> {
    match node {
        Some(node) => read(sink, &node),
        None => Some(default),
    }
}

/// At least three registration landmarks, not all on one line.
fn check_registration_geometry(
    sink: &mut Sink<'_>,
    landmarks: &[Landmark],
    span: &Range<usize>,
    path: &str,
) {
    let points: Vec<Point3<f64>> = landmarks
        .iter()
        .filter(|l| l.register)
        .map(|l| l.position_mm)
        .collect();
    if points.len() < 3 {
        sink.error(
            span,
            path,
            format!(
                "registration needs at least 3 landmarks, got {}",
                points.len()
            ),
        );
        return;
    }
    let spread = off_line_spread_mm(&points);
    if spread < MIN_OFF_LINE_SPREAD_MM {
        sink.error(
            span,
            path,
            format!(
                "registration landmarks are collinear (RMS distance from their best-fit line \
                 {spread:.3} mm, need at least {MIN_OFF_LINE_SPREAD_MM} mm)"
            ),
        );
    }
}

/// RMS distance of the points from their best-fit line along the second principal axis: the
/// square root of the second-largest eigenvalue of their covariance.
fn off_line_spread_mm(points: &[Point3<f64>]) -> f64 {
    let n = points.len() as f64;
    let centroid = points
        .iter()
        .fold(Point3::origin(), |c, p| c + p.coords / n);
    let covariance = points.iter().fold(Matrix3::zeros(), |m, p| {
        let d = p - centroid;
        m + d * d.transpose() / n
    });
    let mut eigenvalues: Vec<f64> = covariance.symmetric_eigenvalues().iter().copied().collect();
    eigenvalues.sort_by(f64::total_cmp);
    eigenvalues.get(1).copied().unwrap_or(0.0).max(0.0).sqrt()
}

/// A printed marker's edge: below 2 mm nothing can be printed and detected, above a metre it is
/// no marker on a patient or a tool. An edge in metres (0.05) falls below the floor, and would
/// otherwise scale every pose of its body by a thousand.
pub const MARKER_EDGE_MM: (f64, f64) = (2.0, 1000.0);

/// A model's bounding-box diagonal: below 5 mm no anatomy worth navigating, above 5 m no
/// patient. A mesh in metres (a head 0.25 across) falls below, one in micrometres above.
pub const MODEL_EXTENT_MM: (f64, f64) = (5.0, 5000.0);

fn plausible_edge_mm(sink: &mut Sink<'_>, node: &Node<'_, '_>, edge_mm: f64) -> Option<f64> {
    let (min_mm, max_mm) = MARKER_EDGE_MM;
    if (min_mm..=max_mm).contains(&edge_mm) {
        return Some(edge_mm);
    }
    sink.error(
        &node.span(),
        &node.path,
        format!(
            "{edge_mm} mm is no printed marker's edge (expected {min_mm}..{max_mm} mm): is it in metres?"
        ),
    );
    None
}

fn plausible_extent(
    sink: &mut Sink<'_>,
    node: &Node<'_, '_>,
    mesh: mesh::TriangleMesh,
) -> Option<mesh::TriangleMesh> {
    let (min_mm, max_mm) = MODEL_EXTENT_MM;
    // A mesh without vertices draws nothing: its loader has its own say.
    let Some((lo, hi)) = mesh.bounds_mm() else {
        return Some(mesh);
    };
    let extent_mm = (hi - lo).norm();
    if (min_mm..=max_mm).contains(&extent_mm) {
        return Some(mesh);
    }
    sink.error(
        &node.span(),
        &node.path,
        format!(
            "the mesh is {extent_mm:.4} mm across (bounding-box diagonal), no anatomy is \
             (expected {min_mm}..{max_mm} mm): is it in metres or micrometres?"
        ),
    );
    None
}

/// The family names a marker or board may use: the predefined families and the application's
/// own dictionaries.
fn family_options(dictionaries: &[CustomDictionary]) -> Vec<(String, MarkerFamily)> {
    MarkerFamily::all()
        .into_iter()
        .map(|f| (f.config_name(), f))
        .chain(dictionaries.iter().map(|d| (d.name.clone(), d.family())))
        .collect()
}

/// The markers a body's `board` lays out, each with its pose on the body, named
/// `<body>/<id>`.
///
/// - `layout = "grid"`: OpenCV's `GridBoard`, `markers_x × markers_y` markers of `marker_mm`
///   with `separation_mm` between them, ids from `first_id` along each row from the top-left.
/// - `layout = "charuco_diamond"`: OpenCV's ChArUco diamond, a 3x3 chessboard of `square_mm`
///   with the four `ids` (`marker_mm`) in its white squares: top, left, right, bottom.
///
/// The board frame is OpenCV's: origin at the board's bottom-left corner, x right, y up, z out
/// of the printed face; `body_from_board` (default identity) places it on the body.
fn board_markers(
    sink: &mut Sink<'_>,
    node: &Node<'_, '_>,
    body: &str,
    families: &[(String, MarkerFamily)],
) -> Option<Vec<(Marker, Isometry3<f64>)>> {
    const LAYOUTS: [(&str, &str); 2] = [("grid", "grid"), ("charuco_diamond", "charuco_diamond")];
    let options: Vec<(&str, MarkerFamily)> =
        families.iter().map(|(n, f)| (n.as_str(), *f)).collect();
    let mut table = node.table(sink)?;
    let layout = table
        .required(sink, "layout")
        .and_then(|n| n.one_of(sink, &LAYOUTS));
    let family_node = table.required(sink, "family");
    let family = family_node.as_ref().and_then(|n| n.one_of(sink, &options));
    let marker_mm = table.required(sink, "marker_mm").and_then(|n| {
        n.positive(sink)
            .and_then(|v| plausible_edge_mm(sink, &n, v))
    });
    let body_from_board = match table.optional("body_from_board") {
        Some(n) => Some(n.pose(sink)?),
        None => Some(Isometry3::identity()),
    };
    // Each marker's centre on the board and its id.
    let mut cells: Vec<([f64; 2], i64)> = Vec::new();
    let mut id_nodes: Vec<Node<'_, '_>> = Vec::new();
    match layout {
        Some("grid") => {
            let count = |sink: &mut Sink<'_>, n: Option<Node<'_, '_>>| {
                let n = n?;
                match n.integer(sink)? {
                    v @ 1..=64 => Some(v as u32),
                    v => {
                        sink.error(
                            &n.span(),
                            &n.path,
                            format!("{v} markers; a grid has 1 to 64 a side"),
                        );
                        None
                    }
                }
            };
            let markers_x = table.required(sink, "markers_x");
            let markers_x = count(sink, markers_x);
            let markers_y = table.required(sink, "markers_y");
            let markers_y = count(sink, markers_y);
            let separation_mm = table
                .required(sink, "separation_mm")
                .and_then(|n| n.positive(sink));
            let first_id = match table.optional("first_id") {
                Some(n) => n.integer(sink),
                None => Some(0),
            };
            if let (Some(mx), Some(my), Some(separation), Some(first), Some(edge)) =
                (markers_x, markers_y, separation_mm, first_id, marker_mm)
            {
                let pitch = edge + separation;
                let height = f64::from(my) * edge + f64::from(my - 1) * separation;
                for row in 0..my {
                    for col in 0..mx {
                        let centre = [
                            f64::from(col) * pitch + edge / 2.0,
                            height - f64::from(row) * pitch - edge / 2.0,
                        ];
                        cells.push((centre, first + i64::from(row * mx + col)));
                    }
                }
            }
        }
        Some("charuco_diamond") => {
            let square_mm = table
                .required(sink, "square_mm")
                .and_then(|n| n.positive(sink));
            let ids = table.required(sink, "ids");
            if let Some(ids) = &ids {
                match ids.array(sink) {
                    Some(items) if items.len() == 4 => id_nodes = items,
                    Some(_) => sink.error(
                        &ids.span(),
                        &ids.path,
                        "a diamond has 4 ids: top, left, right, bottom",
                    ),
                    None => {}
                }
            }
            let read: Vec<Option<i64>> = id_nodes.iter().map(|n| n.integer(sink)).collect();
            if let (Some(square), Some(edge)) = (square_mm, marker_mm) {
                if edge >= square {
                    sink.error(
                        &node.span(),
                        &node.path,
                        format!("marker_mm {edge} must be smaller than square_mm {square}"),
                    );
                }
                // White squares of the 3x3 chessboard, (column, row from the top), in OpenCV's
                // order.
                for (&(col, row), id) in [(1.0, 0.0), (0.0, 1.0), (2.0, 1.0), (1.0, 2.0)]
                    .iter()
                    .zip(&read)
                {
                    if let Some(id) = id {
                        cells.push(([(col + 0.5) * square, (2.5 - row) * square], *id));
                    }
                }
            }
        }
        _ => {}
    }
    table.finish(sink);
    let (Some(family), Some(edge_mm), Some(body_from_board)) = (family, marker_mm, body_from_board)
    else {
        return None;
    };
    if cells.is_empty() {
        return None;
    }
    let mut out = Vec::with_capacity(cells.len());
    for ([x, y], id) in cells {
        let Some(id) = u32::try_from(id).ok().filter(|_| family.contains(id)) else {
            let name = family_node
                .as_ref()
                .and_then(|n| n.name(sink))
                .unwrap_or("?");
            sink.error(
                &node.span(),
                &node.path,
                format!(
                    "the board's id {id} is outside dictionary {name} (valid ids 0..={})",
                    family.marker_count() - 1
                ),
            );
            return None;
        };
        if out.iter().any(|(m, _): &(Marker, _)| m.id == id) {
            sink.error(
                &node.span(),
                &node.path,
                format!("the board has id {id} twice"),
            );
            return None;
        }
        out.push((
            Marker {
                name: format!("{body}/{id}"),
                family,
                id,
                edge_mm,
            },
            body_from_board * Isometry3::translation(x, y, 0.0),
        ));
    }
    Some(out)
}
