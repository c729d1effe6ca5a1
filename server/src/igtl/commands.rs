//! PLUS's command channel: the legacy form, a STRING named `CMD_<uid>` carrying
//! `<Command Name="…" …/>` answered by a STRING named `ACK_<uid>` carrying
//! `<CommandReply Status="SUCCESS|FAIL" Message="…"/>`, and protocol v3's COMMAND answered
//! by an RTS_COMMAND with the same id and name and the same reply text (PLUS
//! `docs/PlusServerCommands.md`).
//! The commands surgnav answers: `RequestChannelIds`, `RequestDeviceIds` (every transform
//! name published, measured yet or not) and `GetTransform` (`TransformName`; the reply's
//! `Message` holds the 16 numbers of the 4×4 matrix, row by row, as PLUS's
//! `UpdateTransform` takes them).
//! `StartRecording`, `StopRecording` and `GetRecordingStatus` drive the server's recorder
//! where the application allows it ([`recording_command`] tells them apart; the peer runs
//! them off the async threads, as they touch the disk, and answers with [`reply`]).
//! Any other command (PLUS's `UpdateTransform`...) is answered `FAIL` with the reason.
//! Pure: the caller gives it the current transforms.

use super::table::Entry;

/// A command and its attributes, as read from the XML element.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Command {
    pub name: String,
    pub attributes: Vec<(String, String)>,
}

/// Reads `<Command Name="X" A="b"/>`: attributes in double quotes, the five XML entities.
/// Enough for PLUS's command strings; not a general XML parser.
pub fn parse(text: &str) -> Result<Command, String> {
    let body = text
        .trim()
        .strip_prefix("<Command")
        .ok_or_else(|| format!("not a <Command> element: {:?}", truncate(text)))?;
    let body = body
        .trim_end()
        .strip_suffix("/>")
        .or_else(|| {
            body.trim_end()
                .strip_suffix("</Command>")
                .and_then(|b| b.trim_end().strip_suffix('>'))
        })
        .ok_or_else(|| "the <Command> element is not closed".to_owned())?;
    let mut attributes = Vec::new();
    let mut rest = body.trim_start();
    while !rest.is_empty() {
        let (key, after) = rest
            .split_once('=')
            .ok_or_else(|| format!("attribute without a value near {:?}", truncate(rest)))?;
        let after = after.trim_start();
        let value_and_rest = after
            .strip_prefix('"')
            .ok_or_else(|| format!("attribute {:?}: value not in double quotes", key.trim()))?;
        let (value, after) = value_and_rest
            .split_once('"')
            .ok_or_else(|| format!("attribute {:?}: unterminated value", key.trim()))?;
        attributes.push((key.trim().to_owned(), unescape(value)));
        rest = after.trim_start();
    }
    let name = attributes
        .iter()
        .find(|(k, _)| k == "Name")
        .map(|(_, v)| v.clone())
        .ok_or_else(|| "the command has no Name attribute".to_owned())?;
    Ok(Command { name, attributes })
}

fn truncate(text: &str) -> String {
    text.chars().take(60).collect()
}

fn unescape(value: &str) -> String {
    value
        .replace("&quot;", "\"")
        .replace("&apos;", "'")
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&amp;", "&")
}

fn escape(value: &str) -> String {
    value
        .replace('&', "&amp;")
        .replace('"', "&quot;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// A command on the server's recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordingCommand {
    Start,
    Stop,
    Status,
}

/// The recording command `text` is, if it is one.
pub fn recording_command(text: &str) -> Option<RecordingCommand> {
    match parse(text).ok()?.name.as_str() {
        "StartRecording" => Some(RecordingCommand::Start),
        "StopRecording" => Some(RecordingCommand::Stop),
        "GetRecordingStatus" => Some(RecordingCommand::Status),
        _ => None,
    }
}

/// A `<CommandReply>` saying whether the command succeeded, and `message`.
pub fn reply(success: bool, message: &str) -> String {
    format!(
        "<CommandReply Status=\"{}\" Message=\"{}\"/>",
        if success { "SUCCESS" } else { "FAIL" },
        escape(message)
    )
}

/// The reply text to `text`, given the transforms published now.
pub fn answer(text: &str, transforms: &[Entry], names: &[String]) -> String {
    let command = match parse(text) {
        Ok(command) => command,
        Err(problem) => return reply(false, &problem),
    };
    let attribute = |key: &str| {
        command
            .attributes
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    };
    match command.name.as_str() {
        "RequestChannelIds" => reply(true, "surgnav"),
        "RequestDeviceIds" => reply(true, &names.join(",")),
        "GetTransform" => {
            let Some(name) = attribute("TransformName") else {
                return reply(false, "GetTransform needs a TransformName");
            };
            match transforms.iter().find(|e| e.name == name) {
                Some(entry) => {
                    let m = entry.transform.matrix();
                    let numbers: Vec<String> = (0..4)
                        .flat_map(|r| (0..4).map(move |c| (r, c)))
                        .map(|(r, c)| format!("{}", m[(r, c)]))
                        .collect();
                    reply(true, &numbers.join(" "))
                }
                None => reply(false, &format!("no transform {name} is published")),
            }
        }
        "StartRecording" | "StopRecording" | "GetRecordingStatus" => reply(
            false,
            &format!(
                "{} is not allowed: the application's [openigtlink] recording_commands is off (or the server has no recorder)",
                command.name
            ),
        ),
        other => reply(
            false,
            &format!("command {other} is not supported by surgnav"),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::igtl::table::TransformStatus;
    use surgnav_igtl::Transform;

    fn entries() -> Vec<Entry> {
        let mut t = Transform::IDENTITY;
        t.rows[0][3] = 12.5;
        vec![Entry {
            name: "PointerToReference".into(),
            transform: t,
            status: TransformStatus::Ok,
            capture_time_ns: 0,
        }]
    }

    #[test]
    fn get_transform_answers_the_published_matrix_row_by_row() {
        let text = answer(
            r#"<Command Name="GetTransform" TransformName="PointerToReference" />"#,
            &entries(),
            &[],
        );
        assert_eq!(
            text,
            r#"<CommandReply Status="SUCCESS" Message="1 0 0 12.5 0 1 0 0 0 0 1 0 0 0 0 1"/>"#
        );
    }

    #[test]
    fn unknown_and_malformed_commands_fail_with_the_reason() {
        assert!(
            answer(r#"<Command Name="UpdateTransform"/>"#, &[], &[])
                .contains("Status=\"FAIL\" Message=\"command UpdateTransform is not supported")
        );
        // Served by the peer when allowed; refused with the reason here.
        let refused = answer(r#"<Command Name="StartRecording"/>"#, &[], &[]);
        assert!(
            refused.contains("Status=\"FAIL\"") && refused.contains("recording_commands is off"),
            "{refused}"
        );
        assert_eq!(
            recording_command(r#"<Command Name="StopRecording" />"#),
            Some(RecordingCommand::Stop)
        );
        assert_eq!(recording_command(r#"<Command Name="GetTransform"/>"#), None);
        assert_eq!(recording_command("not xml"), None);
        assert!(answer("hello", &[], &[]).contains("not a &lt;Command&gt; element"));
        assert!(
            answer(
                r#"<Command Name="GetTransform" TransformName="X/>"#,
                &[],
                &[]
            )
            .contains("FAIL")
        );
        assert!(
            answer(
                r#"<Command Name="GetTransform" TransformName="Nope"/>"#,
                &entries(),
                &[]
            )
            .contains("no transform Nope")
        );
    }

    #[test]
    fn device_ids_list_every_name_published_even_before_it_is_measured() {
        let names = [
            "PointerToReference".to_owned(),
            "ImageToReference".to_owned(),
        ];
        let text = answer(
            r#"<Command Name="RequestDeviceIds"></Command>"#,
            &[],
            &names,
        );
        assert!(
            text.contains("Message=\"PointerToReference,ImageToReference\""),
            "{text}"
        );
    }
}
