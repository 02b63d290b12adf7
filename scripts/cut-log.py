#!/usr/bin/env python3
"""Copy an MCAP log without the messages logged in [start + FROM, start + TO) s.

A gap in the recording, to check what `rig3r process` and `rig3r eval` do
across one (docs/design-notes.md, "Gaps in the log"). Static transforms
(/tf_static) are kept wherever they fall. Needs the `mcap` package
(tests/requirements.txt; scripts/test.sh installs it into .venv).

    .venv/bin/python scripts/cut-log.py sample-logs/5cam-15s.mcap gap.mcap 5 9
"""
import argparse
import sys

from mcap.reader import make_reader
from mcap.writer import Writer


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("input")
    parser.add_argument("output")
    parser.add_argument("from_s", type=float, help="start of the gap, s after the first message")
    parser.add_argument("to_s", type=float, help="end of the gap, s after the first message")
    args = parser.parse_args()
    if not args.to_s > args.from_s:
        parser.error("the gap must end after it starts")
    with open(args.input, "rb") as f_in, open(args.output, "wb") as f_out:
        reader = make_reader(f_in)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            print(f"{args.input}: no summary with statistics", file=sys.stderr)
            return 1
        start = summary.statistics.message_start_time
        writer = Writer(f_out)
        writer.start(profile=reader.get_header().profile, library="rig3r scripts/cut-log.py")
        schema_ids = {
            sid: writer.register_schema(s.name, s.encoding, s.data)
            for sid, s in summary.schemas.items()
        }
        channel_ids = {
            cid: writer.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata
            )
            for cid, c in summary.channels.items()
        }
        kept = dropped = 0
        for _, channel, message in reader.iter_messages(log_time_order=True):
            at_s = (message.log_time - start) / 1e9
            if args.from_s <= at_s < args.to_s and channel.topic != "/tf_static":
                dropped += 1
                continue
            writer.add_message(
                channel_ids[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
            kept += 1
        for attachment in reader.iter_attachments():
            writer.add_attachment(
                attachment.create_time,
                attachment.log_time,
                attachment.name,
                attachment.media_type,
                attachment.data,
            )
        for metadata in reader.iter_metadata():
            writer.add_metadata(metadata.name, metadata.metadata)
        writer.finish()
    print(f"{args.output}: {kept} messages kept, {dropped} dropped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
