# Rewrites the first raw (sonic/*) messages of a sonicd recording with 4 KiB chunks (a small fuzz seed).
import sys
from mcap.reader import make_reader
from mcap.writer import Writer, CompressionType
src, dst, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
with open(src, "rb") as f, open(dst, "wb") as out:
    r = make_reader(f)
    w = Writer(out, chunk_size=4096, compression=CompressionType.ZSTD)
    w.start(profile="", library="sonicd seed")
    schemas, channels = {}, {}
    for m in r.iter_metadata():
        w.add_metadata(m.name, m.metadata)
    raw = (m for m in r.iter_messages(log_time_order=False) if not m[1].topic.startswith("foxglove/"))
    for i, (schema, channel, msg) in enumerate(raw):
        if i >= n:
            break
        if schema and schema.id not in schemas:
            schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
        if channel.id not in channels:
            channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schemas.get(channel.schema_id, 0), channel.metadata)
        w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
    w.finish()
