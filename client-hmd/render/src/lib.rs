//! Headset rendering (wgpu): the scene the wearer sees, drawn at display rate.
