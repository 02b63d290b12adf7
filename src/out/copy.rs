//! Copy an input MCAP's records into the output writer unchanged, streaming
//! (memory bounded by the largest chunk, as in the demux).

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{BufReader, Read, Seek, Write};
use std::path::Path;

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader};

use super::{OutputError, TOPIC_PREFIX};

/// What the copy carried over.
#[derive(Debug, Clone, Default)]
pub struct CopyStats {
    pub schemas: u64,
    pub channels: u64,
    pub messages: u64,
    pub metadata: u64,
    pub attachments: u64,
    /// Messages left out: of earlier `/rig3r/` channels, or of unknown channels.
    pub skipped_messages: u64,
}

/// Copy every schema, channel (same ids), message (same header and bytes),
/// metadata record and attachment of `input` into `out`. A damaged input is
/// copied up to the damage, with a warning; an input that is not MCAP at all
/// is an error.
pub fn copy_input<W: Write + Seek>(
    input: &Path,
    out: &mut mcap::Writer<W>,
    warnings: &mut Vec<String>,
) -> Result<CopyStats, OutputError> {
    let input_error = |detail: String| OutputError::Input {
        path: input.to_path_buf(),
        detail,
    };
    let file = File::open(input).map_err(|source| OutputError::Io {
        path: input.to_path_buf(),
        source,
    })?;
    let mut source = BufReader::with_capacity(1 << 20, file);
    let mut reader = LinearReader::new_with_options(crate::log::linear_reader_options());
    let mut stats = CopyStats::default();
    let mut records = 0u64;
    // Channels whose messages are left out, and channels already warned about.
    let mut skipped_channels = BTreeSet::new();
    let mut warned_channels = BTreeSet::new();
    let mut write_error: Option<mcap::McapError> = None;

    while let Some(event) = reader.next_event() {
        let event = match event {
            Ok(event) => event,
            Err(e) => {
                if records == 0 {
                    return Err(input_error(format!("not a readable MCAP file: {e}")));
                }
                warnings.push(format!(
                    "{}: input ends in damage after {} messages ({e}); the rest is not copied",
                    input.display(),
                    stats.messages
                ));
                break;
            }
        };
        let (opcode, data) = match event {
            LinearReadEvent::ReadRequest(need) => {
                let read = loop {
                    match source.read(reader.insert(need)) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                        Err(source) => {
                            return Err(OutputError::Io {
                                path: input.to_path_buf(),
                                source,
                            })
                        }
                    }
                };
                reader.notify_read(read);
                continue;
            }
            LinearReadEvent::Record { data, opcode } => (opcode, data),
        };
        records += 1;
        let record = match mcap::parse_record(opcode, data) {
            Ok(record) => record,
            Err(e) => {
                warnings.push(format!(
                    "{}: unreadable record (opcode {opcode:#x}) after {} messages: {e}; the rest is not copied",
                    input.display(),
                    stats.messages
                ));
                break;
            }
        };
        let result = match record {
            Record::Schema { header, data } => {
                // Schema id 0 means "no schema" and is never a record.
                if header.id == 0 {
                    Ok(())
                } else {
                    out.add_schema_with_id(header.id, &header.name, &header.encoding, &data)
                        .map(|_| stats.schemas += 1)
                }
            }
            Record::Channel(channel) => {
                if channel.topic.starts_with(TOPIC_PREFIX) {
                    if skipped_channels.insert(channel.id) {
                        warnings.push(format!(
                            "input channel {} is an earlier rig3r result; left out so results never mix",
                            channel.topic
                        ));
                    }
                    Ok(())
                } else {
                    match out.add_channel_with_id(
                        channel.id,
                        channel.schema_id,
                        &channel.topic,
                        &channel.message_encoding,
                        &channel.metadata,
                    ) {
                        Ok(_) => {
                            stats.channels += 1;
                            Ok(())
                        }
                        Err(e) => {
                            skipped_channels.insert(channel.id);
                            warnings.push(format!(
                                "input channel {} (id {}) not copied: {e}",
                                channel.topic, channel.id
                            ));
                            Ok(())
                        }
                    }
                }
            }
            Record::Message { header, data } => {
                if skipped_channels.contains(&header.channel_id) {
                    stats.skipped_messages += 1;
                    Ok(())
                } else {
                    match out.write_to_known_channel(&header, &data) {
                        Ok(()) => {
                            stats.messages += 1;
                            Ok(())
                        }
                        Err(mcap::McapError::UnknownChannel(..)) => {
                            stats.skipped_messages += 1;
                            if warned_channels.insert(header.channel_id) {
                                warnings.push(format!(
                                    "input messages on channel id {} come before (or without) their channel record; left out",
                                    header.channel_id
                                ));
                            }
                            Ok(())
                        }
                        Err(e) => Err(e),
                    }
                }
            }
            Record::Metadata(metadata) => {
                // An earlier run's records would be confused with this run's.
                if metadata.name.starts_with("rig3r.") {
                    Ok(())
                } else {
                    out.write_metadata(&metadata).map(|_| stats.metadata += 1)
                }
            }
            Record::Attachment { header, data, .. } => out
                .attach(&mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data,
                })
                .map(|_| stats.attachments += 1),
            // Indexes, statistics and the summary are rebuilt by the writer.
            _ => Ok(()),
        };
        if let Err(e) = result {
            write_error = Some(e);
            break;
        }
    }
    if let Some(e) = write_error {
        return Err(input_error(format!("copying failed: {e}")));
    }
    if records == 0 {
        return Err(input_error("empty file, no MCAP records".into()));
    }
    Ok(stats)
}
