"""Independent check of our MCAP files: decode every message with the MCAP
project's own Python packages and print per-topic counts as JSON.

usage: decode_all.py LOG.mcap
"""
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory


def main(path):
    counts = {}
    errors = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), Ros2DecoderFactory()])
        summary = reader.get_summary()
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            # Touch fields so a decoder that builds objects lazily is exercised.
            if "Image" in schema.name:
                data = decoded.data
                if len(data) < 100 or data[:2] != b"\xff\xd8":
                    errors.append(f"{channel.topic}: image data is not a JPEG")
    stats = summary.statistics.channel_message_counts if summary and summary.statistics else {}
    by_topic = {summary.channels[cid].topic: n for cid, n in stats.items()} if summary else {}
    print(json.dumps({"counts": counts, "statistics": by_topic, "errors": errors}))


if __name__ == "__main__":
    main(sys.argv[1])
