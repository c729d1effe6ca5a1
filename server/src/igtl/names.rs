//! The names surgnav's transforms get on OpenIGTLink, by PLUS's convention: `AToB` is the
//! matrix that maps points in frame `A` to frame `B` (`b_from_a`), frame names contain no
//! "To", and a device name fits the header's 20 bytes (Slicer names its node after it and
//! reads no long-name metadata).
//!
//! Frames: the patient reference body is `Reference`; another body is its configured name
//! in CamelCase (`pointer_80` → `Pointer80`); a tool's tip is its tool's name plus `Tip`;
//! the preoperative model's space is `Image`; each headset's world is `Hmd1`, `Hmd2`... in
//! the order the headsets are first seen. Any of these can be renamed ([`FrameNames`], from
//! the application file's `[openigtlink]` table).

use std::collections::BTreeMap;

use surgnav_config::{Application, BodyKind};
use surgnav_igtl::DEVICE_NAME_SIZE;

/// Why a set of names cannot be published.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    #[error("OpenIGTLink frame {frame:?} (for {what}): {problem}")]
    BadFrame {
        what: String,
        frame: String,
        problem: &'static str,
    },
    #[error("OpenIGTLink transform {name:?}: {len} bytes, a device name holds at most 20")]
    TooLong { name: String, len: usize },
    #[error(
        "the application has no patient reference body: nothing can be published relative to it"
    )]
    NoReference,
}

/// Frame names that replace the defaults.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FrameNames {
    /// Body id → frame.
    pub bodies: BTreeMap<String, String>,
    /// Tool id → its tip's frame.
    pub tips: BTreeMap<String, String>,
    pub image: Option<String>,
    /// Prefix of the headsets' frames.
    pub headset: Option<String>,
}

/// One published body: its body id and frame name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BodyName {
    pub body_id: String,
    pub frame: String,
    /// `{frame}ToReference`.
    pub to_reference: String,
}

/// One published tool tip.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ToolName {
    pub tool_id: String,
    pub body_id: String,
    /// `{tip}ToReference`.
    pub tip_to_reference: String,
    /// `{tip}To{body}`: the tip calibration.
    pub tip_to_body: String,
}

/// Every transform name of an application, checked once at start.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Names {
    pub reference_body: String,
    pub reference_frame: String,
    pub bodies: Vec<BodyName>,
    pub tools: Vec<ToolName>,
    /// `ImageToReference`.
    pub image_to_reference: String,
    /// Prefix of the headsets' frames (`Hmd` → `ReferenceToHmd1`).
    pub headset_prefix: String,
    /// Transforms left out because their default name does not fit 20 bytes (rename their
    /// frames in `[openigtlink]` to publish them); a configured name that does not fit is
    /// an error instead.
    pub left_out: Vec<String>,
}

/// `pointer_80` → `Pointer80`, `patient-ref` → `PatientRef`.
pub fn camel_case(name: &str) -> String {
    name.split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|part| !part.is_empty())
        .map(|part| {
            let mut chars = part.chars();
            chars.next().map_or_else(String::new, |first| {
                first.to_ascii_uppercase().to_string() + chars.as_str()
            })
        })
        .collect()
}

fn check_frame(what: &str, frame: &str) -> Result<(), NameError> {
    let bad = |problem| NameError::BadFrame {
        what: what.to_owned(),
        frame: frame.to_owned(),
        problem,
    };
    if frame.is_empty() {
        return Err(bad("empty"));
    }
    if !frame.chars().all(|c| c.is_ascii_alphanumeric()) {
        return Err(bad("only ASCII letters and digits are allowed"));
    }
    if frame.contains("To") {
        return Err(bad(
            "contains \"To\", which PLUS and Slicer read as the separator of AToB",
        ));
    }
    Ok(())
}

fn transform_name(from: &str, to: &str) -> Result<String, NameError> {
    let name = format!("{from}To{to}");
    if name.len() > DEVICE_NAME_SIZE {
        return Err(NameError::TooLong {
            len: name.len(),
            name,
        });
    }
    Ok(name)
}

impl Names {
    /// The names of `application`'s bodies and tools, with `frames` replacing the
    /// defaults. `publish` limits the bodies and tools to those ids (none: all of them).
    pub fn new(
        application: &Application,
        frames: &FrameNames,
        publish: Option<&[String]>,
    ) -> Result<Self, NameError> {
        let frame_of =
            |id: &str, default: String| frames.bodies.get(id).cloned().unwrap_or(default);
        let published = |id: &str| publish.is_none_or(|ids| ids.iter().any(|p| p == id));
        let reference = application
            .bodies
            .iter()
            .find(|b| matches!(b.kind, BodyKind::PatientReference))
            .ok_or(NameError::NoReference)?;
        let reference_frame = frame_of(&reference.name, "Reference".to_owned());
        check_frame(&format!("body {}", reference.name), &reference_frame)?;
        let mut body_frames = BTreeMap::new();
        let mut bodies = Vec::new();
        let mut left_out = Vec::new();
        for body in &application.bodies {
            if body.name == reference.name {
                continue;
            }
            let frame = frame_of(&body.name, camel_case(&body.name));
            check_frame(&format!("body {}", body.name), &frame)?;
            body_frames.insert(body.name.clone(), frame.clone());
            if published(&body.name) {
                let configured = frames.bodies.contains_key(&body.name);
                match transform_name(&frame, &reference_frame) {
                    Ok(to_reference) => bodies.push(BodyName {
                        body_id: body.name.clone(),
                        to_reference,
                        frame,
                    }),
                    Err(NameError::TooLong { name, .. }) if !configured => left_out.push(name),
                    Err(e) => return Err(e),
                }
            }
        }
        let mut tools = Vec::new();
        for tool in &application.tools {
            if !published(&tool.name) {
                continue;
            }
            let tip = frames
                .tips
                .get(&tool.name)
                .cloned()
                .unwrap_or_else(|| camel_case(&tool.name) + "Tip");
            check_frame(&format!("tool {}", tool.name), &tip)?;
            let body_frame = body_frames
                .get(&tool.body)
                .cloned()
                .unwrap_or_else(|| reference_frame.clone());
            let configured =
                frames.tips.contains_key(&tool.name) || frames.bodies.contains_key(&tool.body);
            match (
                transform_name(&tip, &reference_frame),
                transform_name(&tip, &body_frame),
            ) {
                (Ok(tip_to_reference), Ok(tip_to_body)) => tools.push(ToolName {
                    tool_id: tool.name.clone(),
                    body_id: tool.body.clone(),
                    tip_to_reference,
                    tip_to_body,
                }),
                (Err(NameError::TooLong { name, .. }), _)
                | (_, Err(NameError::TooLong { name, .. }))
                    if !configured =>
                {
                    left_out.push(name);
                }
                (Err(e), _) | (_, Err(e)) => return Err(e),
            }
        }
        let image = frames.image.clone().unwrap_or_else(|| "Image".to_owned());
        check_frame("the model's image space", &image)?;
        let headset_prefix = frames.headset.clone().unwrap_or_else(|| "Hmd".to_owned());
        check_frame("headsets", &headset_prefix)?;
        // The longest headset name this prefix makes (up to 99 headsets).
        transform_name(&reference_frame, &format!("{headset_prefix}99"))?;
        Ok(Self {
            reference_body: reference.name.clone(),
            image_to_reference: transform_name(&image, &reference_frame)?,
            reference_frame,
            bodies,
            tools,
            headset_prefix,
            left_out,
        })
    }

    /// `ReferenceToHmd{n}` for the `index`-th headset seen (0-based).
    pub fn reference_to_headset(&self, index: usize) -> String {
        format!(
            "{}To{}{}",
            self.reference_frame,
            self.headset_prefix,
            index + 1
        )
    }

    /// Every name that can be published (headsets: the first one).
    pub fn all(&self) -> Vec<String> {
        let mut out: Vec<String> = self.bodies.iter().map(|b| b.to_reference.clone()).collect();
        for tool in &self.tools {
            out.push(tool.tip_to_reference.clone());
            out.push(tool.tip_to_body.clone());
        }
        out.push(self.image_to_reference.clone());
        out.push(self.reference_to_headset(0));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn minimal() -> Application {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/examples/minimal.toml"
        );
        surgnav_config::load(std::path::Path::new(path)).unwrap()
    }

    /// The application's own `[openigtlink]` frame names.
    fn configured(app: &Application) -> FrameNames {
        FrameNames {
            bodies: app.openigtlink.body_frames.iter().cloned().collect(),
            tips: app.openigtlink.tip_frames.iter().cloned().collect(),
            ..FrameNames::default()
        }
    }

    #[test]
    fn minimal_application_publishes_plus_style_names() {
        let app = minimal();
        let names = Names::new(&app, &configured(&app), None).unwrap();
        assert_eq!(
            names.all(),
            [
                "PointerToReference",
                "StylusTipToReference",
                "StylusTipToPointer",
                "ImageToReference",
                "ReferenceToHmd1"
            ]
        );
        assert!(names.left_out.is_empty());
    }

    #[test]
    fn a_default_tip_name_one_byte_too_long_leaves_the_tool_out_and_says_so() {
        let names = Names::new(&minimal(), &FrameNames::default(), None).unwrap();
        assert_eq!(names.left_out, ["PointerTipToReference"]);
        assert!(names.tools.is_empty());
        assert_eq!(
            names.all(),
            ["PointerToReference", "ImageToReference", "ReferenceToHmd1"]
        );
    }

    #[test]
    fn every_example_application_publishes_every_body_and_tool_under_names_that_fit() {
        for file in [
            "minimal.toml",
            "rib_fracture.toml",
            "ventricular_catheter.toml",
        ] {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../config/examples")
                .join(file);
            let app = surgnav_config::load(&path).unwrap();
            let names = Names::new(&app, &configured(&app), None).unwrap();
            assert!(names.left_out.is_empty(), "{file}: {:?}", names.left_out);
            assert_eq!(names.bodies.len() + 1, app.bodies.len(), "{file}");
            assert_eq!(names.tools.len(), app.tools.len(), "{file}");
        }
    }

    #[test]
    fn camel_case_drops_separators() {
        assert_eq!(camel_case("pointer_80"), "Pointer80");
        assert_eq!(camel_case("patient-ref"), "PatientRef");
        assert_eq!(camel_case("x"), "X");
    }

    #[test]
    fn frames_with_to_or_names_over_20_bytes_are_refused() {
        let app = minimal();
        let renamed = |id: &str, frame: &str| {
            let frames = FrameNames {
                bodies: BTreeMap::from([(id.to_owned(), frame.to_owned())]),
                ..FrameNames::default()
            };
            Names::new(&app, &frames, None)
        };
        assert!(matches!(
            renamed("pointer", "ToolTop"),
            Err(NameError::BadFrame { .. })
        ));
        assert!(matches!(
            renamed("pointer", "VeryLongStylusName"),
            Err(NameError::TooLong { .. })
        ));
        // A configured frame makes a name that does not fit an error, not a silent omission:
        // the pointer renamed Stylus keeps its default tip PointerTip, 21 bytes to Reference.
        assert!(matches!(
            renamed("pointer", "Stylus"),
            Err(NameError::TooLong { name, len: 21 }) if name == "PointerTipToReference"
        ));
        let frames = FrameNames {
            bodies: BTreeMap::from([("pointer".to_owned(), "Stylus".to_owned())]),
            tips: BTreeMap::from([("pointer".to_owned(), "StylusTip".to_owned())]),
            ..FrameNames::default()
        };
        let names = Names::new(&app, &frames, None).unwrap();
        assert_eq!(names.tools[0].tip_to_body, "StylusTipToStylus");
        assert_eq!(names.bodies[0].to_reference, "StylusToReference");
    }

    #[test]
    fn default_names_over_20_bytes_are_left_out_and_named() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/examples/ventricular_catheter.toml"
        );
        let app = surgnav_config::load(std::path::Path::new(path)).unwrap();
        let names = Names::new(&app, &FrameNames::default(), None).unwrap();
        assert!(
            names
                .left_out
                .contains(&"TableReferenceToReference".to_owned()),
            "{:?}",
            names.left_out
        );
        assert!(names.all().contains(&"Pointer80ToReference".to_owned()));
        assert!(names.all().iter().all(|n| n.len() <= 20));
    }

    #[test]
    fn publish_limits_bodies_and_tools() {
        let names = Names::new(
            &minimal(),
            &FrameNames::default(),
            Some(&["pointer".to_owned()][..]),
        )
        .unwrap();
        assert_eq!(names.bodies.len(), 1);
        let none = Names::new(&minimal(), &FrameNames::default(), Some(&[][..])).unwrap();
        assert!(none.bodies.is_empty() && none.tools.is_empty());
    }
}
