//! Which topics a bag has, from each file's summary section (or, for a file without one, a
//! first pass over its messages), and which of them the conversion reads.

use std::collections::BTreeMap;

use super::msgs::schema;
use super::{BagError, BagFile, BagOptions};

/// One topic of the bag: its schema and message count.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    pub schema: String,
    pub encoding: String,
    pub messages: u64,
}

/// How a camera topic carries its images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageKind {
    Compressed,
    Raw,
}

/// How an audio topic carries its samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AudioKind {
    /// `AudioDataStamped`: the start time is the first message's `header.stamp`.
    Stamped,
    /// `AudioData`: the start time is the first message's log time.
    Plain,
}

/// The topics of a bag and the order of its files.
#[derive(Debug, Default)]
pub struct Inventory {
    pub topics: BTreeMap<String, TopicInfo>,
    /// Each file's first log time, ns (files are read in this order).
    pub first_log_time_ns: Vec<Option<u64>>,
}

/// The topics the conversion reads.
#[derive(Debug, Clone)]
pub struct Selection {
    pub image_topic: String,
    pub image_kind: ImageKind,
    pub camera_info_topic: String,
    pub audio_topic: String,
    pub audio_kind: AudioKind,
    pub audio_info_topic: String,
}

pub const TF_TOPIC: &str = "/tf";
pub const TF_STATIC_TOPIC: &str = "/tf_static";

impl Inventory {
    /// Reads each file's summary (channels and message counts, no message read); a file
    /// without a usable summary is scanned message by message instead.
    pub fn scan(files: &[BagFile]) -> Result<Self, BagError> {
        let mut inventory = Self::default();
        for file in files {
            let first = match file.summary() {
                Some(summary) => inventory.add_summary(&summary),
                None => inventory.add_messages(file)?,
            };
            inventory.first_log_time_ns.push(first);
        }
        Ok(inventory)
    }

    fn add_topic(&mut self, channel: &mcap::Channel, messages: u64) {
        let info = self
            .topics
            .entry(channel.topic.clone())
            .or_insert_with(|| TopicInfo {
                schema: channel
                    .schema
                    .as_ref()
                    .map_or_else(String::new, |s| s.name.clone()),
                encoding: channel.message_encoding.clone(),
                messages: 0,
            });
        info.messages += messages;
    }

    /// Topics with messages, by the summary's statistics; returns the first log time.
    fn add_summary(&mut self, summary: &mcap::Summary) -> Option<u64> {
        let stats = summary.stats.as_ref()?;
        for (id, channel) in &summary.channels {
            let messages = stats.channel_message_counts.get(id).copied().unwrap_or(0);
            if messages > 0 {
                self.add_topic(channel, messages);
            }
        }
        (stats.message_count > 0).then_some(stats.message_start_time)
    }

    fn add_messages(&mut self, file: &BagFile) -> Result<Option<u64>, BagError> {
        let mut first = None;
        file.for_each_message(|message| {
            first.get_or_insert(message.log_time);
            self.add_topic(&message.channel, 1);
            Ok(())
        })?;
        Ok(first)
    }

    /// Topics whose schema is one of `schemas`.
    fn topics_of(&self, schemas: &[&str]) -> Vec<&str> {
        self.topics
            .iter()
            .filter(|(_, info)| schemas.contains(&info.schema.as_str()))
            .map(|(topic, _)| topic.as_str())
            .collect()
    }

    /// The topic named by `parameter`, or the bag's only topic of `schemas`.
    fn choose(
        &self,
        what: &'static str,
        parameter: &'static str,
        given: Option<&str>,
        schemas: &[&str],
    ) -> Result<String, BagError> {
        let candidates = self.topics_of(schemas);
        let listed = || candidates.iter().map(|t| t.to_string()).collect();
        if let Some(topic) = given {
            return if candidates.contains(&topic) {
                Ok(topic.to_string())
            } else {
                Err(BagError::TopicNotFound {
                    what,
                    parameter,
                    topic: topic.to_string(),
                    candidates: listed(),
                })
            };
        }
        match candidates.as_slice() {
            [only] => Ok(only.to_string()),
            [] => Err(BagError::NoTopic {
                what,
                schemas: schemas.join(" or "),
                topics: self.topics.keys().cloned().collect(),
            }),
            _ => Err(BagError::AmbiguousTopic {
                what,
                parameter,
                candidates: listed(),
            }),
        }
    }

    /// Picks the image, camera model and audio topics by the options or the contract's
    /// defaults.
    pub fn select(&self, options: &BagOptions) -> Result<Selection, BagError> {
        let image_topic = self.choose(
            "camera images",
            "image_topic",
            options.image_topic.as_deref(),
            &[schema::COMPRESSED_IMAGE, schema::IMAGE],
        )?;
        let image_kind = match self.topics[&image_topic].schema.as_str() {
            schema::IMAGE => ImageKind::Raw,
            _ => ImageKind::Compressed,
        };
        let camera_info_topic = self.choose(
            "camera model",
            "camera_info_topic",
            options.camera_info_topic.as_deref(),
            &[schema::CAMERA_INFO],
        )?;
        let audio_topic = self.choose(
            "audio",
            "audio_topic",
            options.audio_topic.as_deref(),
            &[schema::AUDIO_DATA_STAMPED, schema::AUDIO_DATA],
        )?;
        let audio_kind = match self.topics[&audio_topic].schema.as_str() {
            schema::AUDIO_DATA => AudioKind::Plain,
            _ => AudioKind::Stamped,
        };
        let audio_info_topic = self.choose(
            "audio format",
            "audio_info_topic",
            options.audio_info_topic.as_deref(),
            &[schema::AUDIO_INFO],
        )?;
        for topic in [
            &image_topic,
            &camera_info_topic,
            &audio_topic,
            &audio_info_topic,
        ] {
            let encoding = &self.topics[topic].encoding;
            if encoding != "cdr" {
                return Err(BagError::MessageEncoding {
                    topic: topic.clone(),
                    encoding: encoding.clone(),
                });
            }
        }
        Ok(Selection {
            image_topic,
            image_kind,
            camera_info_topic,
            audio_topic,
            audio_kind,
            audio_info_topic,
        })
    }
}
