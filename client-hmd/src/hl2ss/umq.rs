//! The Unity message queue (port 3816) of hl2ss's Unity sample, as bytes.
//!
//! Each message is `u32 command_id, u32 size, size bytes` (little-endian); the headset answers
//! one `u32` per message, in order. The commands are those the sample's `RemoteUnityScene.cs`
//! handles (listed in hl2ss's `viewer/hl2ss_rus.py`); implemented from the documented layouts,
//! no hl2ss code copied. Outside a display list the sample handles one message per Unity
//! frame, so batches go between [`Command::BeginDisplayList`] and [`Command::EndDisplayList`].
//!
//! Transforms are in Unity's frame (left-handed: hl2ss's world with z flipped, metres);
//! `surgnav_hmd::frames::unity_pose_m` converts.

use super::wire::WireError;

/// What `create_primitive` makes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Primitive {
    Sphere = 0,
    Capsule = 1,
    /// Unity's cylinder: 1 m across, 2 m long along its local +y.
    Cylinder = 2,
    Cube = 3,
    Plane = 4,
    Quad = 5,
}

impl Primitive {
    fn from_u32(value: u32) -> Self {
        match value {
            0 => Self::Sphere,
            1 => Self::Capsule,
            2 => Self::Cylinder,
            3 => Self::Cube,
            4 => Self::Plane,
            // The sample makes a quad of anything else.
            _ => Self::Quad,
        }
    }
}

/// Which object a command addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TargetMode {
    /// The key in the command.
    UseId = 0,
    /// The last object created (the key is ignored): lets one display list create and set up
    /// an object without waiting for its key.
    UseLast = 1,
}

/// A pose in Unity's frame: metres, rotation quaternion `(x, y, z, w)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnityTransform {
    pub position_m: [f32; 3],
    pub rotation_xyzw: [f32; 4],
    pub scale: [f32; 3],
}

/// One message to the Unity sample.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Answers the new object's key; the object starts inactive.
    CreatePrimitive(Primitive),
    SetActive {
        key: u32,
        active: bool,
    },
    /// World-anchored (un-parents the object).
    SetWorldTransform {
        key: u32,
        transform: UnityTransform,
    },
    /// Relative to the main camera: head-locked.
    SetLocalTransform {
        key: u32,
        transform: UnityTransform,
    },
    SetColor {
        key: u32,
        rgba: [f32; 4],
    },
    /// PNG or JPG file bytes; empty clears the texture.
    SetTexture {
        key: u32,
        image: Vec<u8>,
    },
    /// Answers the new text object's key.
    CreateText,
    SetText {
        key: u32,
        font_size: f32,
        rgba: [f32; 4],
        text: String,
    },
    Say(String),
    Remove(u32),
    RemoveAll,
    BeginDisplayList,
    EndDisplayList,
    SetTargetMode(TargetMode),
    /// A command this codec does not know (what a fake server answers 0 to).
    Other {
        id: u32,
        params: Vec<u8>,
    },
}

/// Bytes of a message header.
pub const MESSAGE_HEADER_LEN: usize = 8;

fn put_transform(out: &mut Vec<u8>, key: u32, t: &UnityTransform) {
    out.extend_from_slice(&key.to_le_bytes());
    for v in t.position_m.iter().chain(&t.rotation_xyzw).chain(&t.scale) {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

fn put_rgba(out: &mut Vec<u8>, rgba: &[f32; 4]) {
    for v in rgba {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

impl Command {
    pub fn id(&self) -> u32 {
        match self {
            Self::CreatePrimitive(_) => 0,
            Self::SetActive { .. } => 1,
            Self::SetWorldTransform { .. } => 2,
            Self::SetLocalTransform { .. } => 3,
            Self::SetColor { .. } => 4,
            Self::SetTexture { .. } => 5,
            Self::CreateText => 6,
            Self::SetText { .. } => 7,
            Self::Say(_) => 8,
            Self::Remove(_) => 16,
            Self::RemoveAll => 17,
            Self::BeginDisplayList => 18,
            Self::EndDisplayList => 19,
            Self::SetTargetMode(_) => 20,
            Self::Other { id, .. } => *id,
        }
    }

    fn params(&self) -> Vec<u8> {
        let mut out = Vec::new();
        match self {
            Self::CreatePrimitive(p) => out.extend_from_slice(&(*p as u32).to_le_bytes()),
            Self::SetActive { key, active } => {
                out.extend_from_slice(&key.to_le_bytes());
                out.extend_from_slice(&u32::from(*active).to_le_bytes());
            }
            Self::SetWorldTransform { key, transform }
            | Self::SetLocalTransform { key, transform } => {
                put_transform(&mut out, *key, transform);
            }
            Self::SetColor { key, rgba } => {
                out.extend_from_slice(&key.to_le_bytes());
                put_rgba(&mut out, rgba);
            }
            Self::SetTexture { key, image } => {
                out.extend_from_slice(&key.to_le_bytes());
                out.extend_from_slice(image);
            }
            Self::SetText {
                key,
                font_size,
                rgba,
                text,
            } => {
                out.extend_from_slice(&key.to_le_bytes());
                out.extend_from_slice(&font_size.to_le_bytes());
                put_rgba(&mut out, rgba);
                out.extend_from_slice(text.as_bytes());
            }
            Self::Say(text) => out.extend_from_slice(text.as_bytes()),
            Self::Remove(key) => out.extend_from_slice(&key.to_le_bytes()),
            Self::SetTargetMode(mode) => out.extend_from_slice(&(*mode as u32).to_le_bytes()),
            Self::Other { params, .. } => out.extend_from_slice(params),
            Self::CreateText | Self::RemoveAll | Self::BeginDisplayList | Self::EndDisplayList => {}
        }
        out
    }

    /// Appends the message (header and parameters) to `out`.
    pub fn encode(&self, out: &mut Vec<u8>) {
        let params = self.params();
        out.extend_from_slice(&self.id().to_le_bytes());
        out.extend_from_slice(&(params.len() as u32).to_le_bytes());
        out.extend_from_slice(&params);
    }

    /// Reads a message's parameters (what a fake Unity sample receives). Unknown ids are kept
    /// as [`Command::Other`]; a known id with parameters of the wrong length is an error.
    pub fn decode(id: u32, params: &[u8]) -> Result<Self, WireError> {
        let floats = |bytes: &[u8]| -> Vec<f32> {
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        };
        let u32_at = |offset: usize| -> u32 {
            params
                .get(offset..offset + 4)
                .map_or(0, |c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        };
        let need = |what: &'static str, expected: usize| {
            if params.len() == expected {
                Ok(())
            } else {
                Err(WireError::Length {
                    what,
                    expected,
                    actual: params.len(),
                })
            }
        };
        let at_least = |what: &'static str, expected: usize| {
            if params.len() >= expected {
                Ok(())
            } else {
                Err(WireError::Length {
                    what,
                    expected,
                    actual: params.len(),
                })
            }
        };
        let transform = |what| -> Result<(u32, UnityTransform), WireError> {
            need(what, 44)?;
            let f = floats(&params[4..]);
            Ok((
                u32_at(0),
                UnityTransform {
                    position_m: [f[0], f[1], f[2]],
                    rotation_xyzw: [f[3], f[4], f[5], f[6]],
                    scale: [f[7], f[8], f[9]],
                },
            ))
        };
        Ok(match id {
            0 => {
                need("create_primitive", 4)?;
                Self::CreatePrimitive(Primitive::from_u32(u32_at(0)))
            }
            1 => {
                need("set_active", 8)?;
                Self::SetActive {
                    key: u32_at(0),
                    active: u32_at(4) != 0,
                }
            }
            2 => {
                let (key, transform) = transform("set_world_transform")?;
                Self::SetWorldTransform { key, transform }
            }
            3 => {
                let (key, transform) = transform("set_local_transform")?;
                Self::SetLocalTransform { key, transform }
            }
            4 => {
                need("set_color", 20)?;
                let f = floats(&params[4..]);
                Self::SetColor {
                    key: u32_at(0),
                    rgba: [f[0], f[1], f[2], f[3]],
                }
            }
            5 => {
                at_least("set_texture", 4)?;
                Self::SetTexture {
                    key: u32_at(0),
                    image: params[4..].to_vec(),
                }
            }
            6 => Self::CreateText,
            7 => {
                at_least("set_text", 24)?;
                let f = floats(&params[4..24]);
                let text =
                    String::from_utf8(params[24..].to_vec()).map_err(|_| WireError::Field {
                        field: "set_text text",
                        value: format!("{} bytes", params.len() - 24),
                        reason: "not UTF-8",
                    })?;
                Self::SetText {
                    key: u32_at(0),
                    font_size: f[0],
                    rgba: [f[1], f[2], f[3], f[4]],
                    text,
                }
            }
            8 => Self::Say(String::from_utf8_lossy(params).into_owned()),
            16 => {
                need("remove", 4)?;
                Self::Remove(u32_at(0))
            }
            17 => Self::RemoveAll,
            18 => Self::BeginDisplayList,
            19 => Self::EndDisplayList,
            20 => {
                need("set_target_mode", 4)?;
                Self::SetTargetMode(if u32_at(0) == 1 {
                    TargetMode::UseLast
                } else {
                    TargetMode::UseId
                })
            }
            _ => Self::Other {
                id,
                params: params.to_vec(),
            },
        })
    }
}

/// Commands to send at once, and how many answers they will get.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CommandBuffer {
    commands: Vec<Command>,
}

impl CommandBuffer {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn push(&mut self, command: Command) -> &mut Self {
        self.commands.push(command);
        self
    }
    pub fn commands(&self) -> &[Command] {
        &self.commands
    }
    pub fn len(&self) -> usize {
        self.commands.len()
    }
    pub fn is_empty(&self) -> bool {
        self.commands.is_empty()
    }
    /// `commands` between begin and end display list, so the sample applies them in one
    /// Unity frame.
    pub fn display_list(commands: impl IntoIterator<Item = Command>) -> Self {
        let mut buffer = Self::new();
        buffer.push(Command::BeginDisplayList);
        buffer.commands.extend(commands);
        buffer.push(Command::EndDisplayList);
        buffer
    }
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        for command in &self.commands {
            command.encode(&mut out);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn words(bytes: &[u8]) -> String {
        bytes
            .chunks(4)
            .map(|c| c.iter().map(|b| format!("{b:02x}")).collect::<String>())
            .collect::<Vec<_>>()
            .join(" ")
    }

    fn f(v: f32) -> String {
        v.to_le_bytes().iter().map(|b| format!("{b:02x}")).collect()
    }

    #[test]
    fn the_cube_example_is_the_documented_156_bytes() {
        let transform = UnityTransform {
            position_m: [0.0, 0.0, 1.0],
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            scale: [0.2, 0.2, 0.2],
        };
        let buffer = CommandBuffer::display_list([
            Command::RemoveAll,
            Command::CreatePrimitive(Primitive::Cube),
            Command::SetTargetMode(TargetMode::UseLast),
            Command::SetWorldTransform { key: 0, transform },
            Command::SetColor {
                key: 0,
                rgba: [1.0, 0.0, 0.0, 1.0],
            },
            Command::SetActive {
                key: 0,
                active: true,
            },
            Command::SetTargetMode(TargetMode::UseId),
        ]);
        let bytes = buffer.to_bytes();
        assert_eq!(bytes.len(), 156);
        assert_eq!(buffer.len(), 9);
        let (z, one, p2) = (f(0.0), f(1.0), f(0.2));
        let expected = [
            "12000000 00000000".to_owned(),
            "11000000 00000000".to_owned(),
            "00000000 04000000 03000000".to_owned(),
            "14000000 04000000 01000000".to_owned(),
            format!("02000000 2c000000 00000000 {z} {z} {one} {z} {z} {z} {one} {p2} {p2} {p2}"),
            format!("04000000 14000000 00000000 {one} {z} {z} {one}"),
            "01000000 08000000 00000000 01000000".to_owned(),
            "14000000 04000000 00000000".to_owned(),
            "13000000 00000000".to_owned(),
        ]
        .join(" ");
        assert_eq!(words(&bytes), expected);
    }

    #[test]
    fn every_command_decodes_to_itself() {
        let transform = UnityTransform {
            position_m: [0.1, -0.2, 0.3],
            rotation_xyzw: [0.0, 0.6, 0.0, 0.8],
            scale: [1.0, 2.0, 3.0],
        };
        let commands = [
            Command::CreatePrimitive(Primitive::Cylinder),
            Command::SetActive {
                key: 7,
                active: false,
            },
            Command::SetWorldTransform { key: 3, transform },
            Command::SetLocalTransform { key: 4, transform },
            Command::SetColor {
                key: 5,
                rgba: [0.1, 0.2, 0.3, 0.4],
            },
            Command::SetTexture {
                key: 6,
                image: vec![0x89, b'P', b'N', b'G'],
            },
            Command::CreateText,
            Command::SetText {
                key: 8,
                font_size: 0.2,
                rgba: [1.0, 1.0, 0.0, 1.0],
                text: "3.2 mm → target".to_owned(),
            },
            Command::Say("tracking lost".to_owned()),
            Command::Remove(9),
            Command::RemoveAll,
            Command::BeginDisplayList,
            Command::EndDisplayList,
            Command::SetTargetMode(TargetMode::UseLast),
            Command::Other {
                id: 15,
                params: vec![1, 2, 3],
            },
        ];
        for command in commands {
            let mut bytes = Vec::new();
            command.encode(&mut bytes);
            let size = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
            assert_eq!(size, bytes.len() - MESSAGE_HEADER_LEN);
            let decoded = Command::decode(command.id(), &bytes[MESSAGE_HEADER_LEN..]).unwrap();
            assert_eq!(decoded, command);
        }
    }

    #[test]
    fn a_transform_of_the_wrong_length_is_an_error() {
        assert_eq!(
            Command::decode(2, &[0; 40]),
            Err(WireError::Length {
                what: "set_world_transform",
                expected: 44,
                actual: 40
            })
        );
    }
}
