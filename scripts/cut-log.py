#!/usr/bin/env python3
"""Copy an MCAP log without the messages logged in [start + FROM, start + TO) s.

A gap in the recording, to check what `rig3r process` and `rig3r eval` do
across one (docs/design-notes.md, "Gaps in the log"); with `--topics`, only
those channels lose their messages (a camera dropping out), and with
`--keep-every N` every N-th of their messages in the range is kept (a
camera at a lower rate). Static transforms (/tf_static) are kept wherever
they fall. Needs the `mcap` package (tests/requirements.txt;
scripts/test.sh installs it into .venv).

    .venv/bin/python scripts/cut-log.py sample-logs/5cam-15s.mcap gap.mcap 5 9
    .venv/bin/python scripts/cut-log.py sample-logs/5cam-15s.mcap half.mcap 0 1000 \
        --topics /camera/side_left/compressed /camera/side_right/compressed --keep-every 2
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
    parser.add_argument(
        "--topics", nargs="+", help="cut only these channels (default: every channel)"
    )
    parser.add_argument(
        "--keep-every",
        type=int,
        default=0,
        metavar="N",
        help="keep every N-th message of a cut channel in the range, from its first (default: none)",
    )
    args = parser.parse_args()
    if args.keep_every < 0:
        parser.error("--keep-every must be at least 1")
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
        seen_in_range = {}
        for _, channel, message in reader.iter_messages(log_time_order=True):
            at_s = (message.log_time - start) / 1e9
            cut = (
                args.from_s <= at_s < args.to_s
                and channel.topic != "/tf_static"
                and (args.topics is None or channel.topic in args.topics)
            )
            if cut:
                index = seen_in_range.get(channel.topic, 0)
                seen_in_range[channel.topic] = index + 1
                if args.keep_every == 0 or index % args.keep_every != 0:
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
