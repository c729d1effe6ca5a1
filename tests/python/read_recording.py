"""An independent reader of a surgnav MCAP recording: the `mcap` package reads the file and
`mcap-protobuf-support` decodes every protobuf message from the schema embedded in the file
(no surgnav code); JSON channels are parsed as JSON. Prints one JSON object: the header's
profile, the summary's presence, the metadata, every channel with its schema and count, and
for the checks of the Rust test the images' sizes (from the JPEG's SOF header), the
transforms and the tracking updates. Exits non-zero if any message cannot be decoded."""

import json
import sys

from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def jpeg_size(data):
    """(width, height) from a baseline or progressive JPEG's SOFn segment."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError(f"no marker at byte {i}")
        marker = data[i + 1]
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        i += 2 + length
    raise ValueError("no SOF segment")


def main(path):
    out = {"channels": {}, "metadata": {}, "images": [], "transforms": [], "tracking": [],
           "session": [], "calibrations": 0, "timings": 0, "frame_info": 0}
    factory = DecoderFactory()
    decoders = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        out["profile"] = header.profile
        out["has_summary"] = reader.get_summary() is not None
        for record in reader.iter_metadata():
            out["metadata"][record.name] = dict(record.metadata)
        for schema, channel, message in reader.iter_messages():
            entry = out["channels"].setdefault(channel.topic, {
                "schema": schema.name if schema else "",
                "schema_encoding": schema.encoding if schema else "",
                "message_encoding": channel.message_encoding,
                "metadata": dict(channel.metadata),
                "count": 0,
            })
            entry["count"] += 1
            if channel.message_encoding == "json":
                value = json.loads(message.data)
                if channel.topic == "/session":
                    out["session"].append(value)
                continue
            if channel.id not in decoders:
                decoder = factory.decoder_for(channel.message_encoding, schema)
                if decoder is None:
                    raise SystemExit(f"{channel.topic}: no decoder for {schema.name}")
                decoders[channel.id] = decoder
            decoded = decoders[channel.id](message.data)
            name = schema.name
            if name == "foxglove.CompressedImage":
                width, height = jpeg_size(decoded.data)
                out["images"].append({
                    "topic": channel.topic, "log_time": message.log_time,
                    "stamp_ns": decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos,
                    "frame_id": decoded.frame_id, "format": decoded.format,
                    "width": width, "height": height, "bytes": len(decoded.data),
                })
            elif name == "foxglove.FrameTransforms":
                for t in decoded.transforms:
                    out["transforms"].append({
                        "topic": channel.topic, "log_time": message.log_time,
                        "parent": t.parent_frame_id, "child": t.child_frame_id,
                        "translation_m": [t.translation.x, t.translation.y, t.translation.z],
                        "rotation_xyzw": [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w],
                    })
            elif name == "surgnav.v1.TrackingUpdate":
                value = MessageToDict(decoded, preserving_proto_field_name=True)
                value["topic"] = channel.topic
                value["log_time"] = message.log_time
                out["tracking"].append(value)
            elif name == "foxglove.CameraCalibration":
                out["calibrations"] += 1
            elif name == "surgnav.recording.v1.StageTimings":
                out["timings"] += 1
            elif name == "surgnav.recording.v1.FrameInfo":
                out["frame_info"] += 1
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
