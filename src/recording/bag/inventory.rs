//! The first pass over a bag: which topics it has, and the small messages (transforms, camera
//! model, audio format) that decide how the second pass reads the large ones.

use std::collections::BTreeMap;

use super::msgs::{self, schema, AudioInfo, CameraInfo, TfMessage};
use super::tf::TfTree;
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

/// What the first pass learnt.
#[derive(Debug, Default)]
pub struct Inventory {
    pub topics: BTreeMap<String, TopicInfo>,
    pub tf: TfTree,
    /// The first `CameraInfo` of each topic.
    pub camera_infos: BTreeMap<String, CameraInfo>,
    /// The first `AudioInfo` of each topic.
    pub audio_infos: BTreeMap<String, AudioInfo>,
    /// Each file's first log time, ns (files are read in this order).
    pub first_log_time_ns: Vec<Option<u64>>,
}

/// The topics the conversion reads.
#[derive(Debug, Clone)]
pub struct Selection {
    pub image_topic: String,
    pub image_kind: ImageKind,
    pub camera_info: CameraInfo,
    pub audio_topic: String,
    pub audio_kind: AudioKind,
    pub audio_info: AudioInfo,
}

pub const TF_TOPIC: &str = "/tf";
pub const TF_STATIC_TOPIC: &str = "/tf_static";

impl Inventory {
    /// Reads every message of every file once; decodes only transforms, `CameraInfo` and
    /// `AudioInfo`.
    pub fn scan(files: &[BagFile]) -> Result<Self, BagError> {
        let mut inventory = Self::default();
        for file in files {
            let mut first = None;
            for message in file.messages()? {
                let message = message.map_err(|e| file.corrupt(e))?;
                first.get_or_insert(message.log_time);
                let topic = &message.channel.topic;
                let schema_name = message
                    .channel
                    .schema
                    .as_ref()
                    .map_or("", |s| s.name.as_str());
                let info = inventory
                    .topics
                    .entry(topic.clone())
                    .or_insert_with(|| TopicInfo {
                        schema: schema_name.to_string(),
                        encoding: message.channel.message_encoding.clone(),
                        messages: 0,
                    });
                info.messages += 1;
                let decode_error = |error| BagError::Decode {
                    file: file.name.clone(),
                    topic: topic.clone(),
                    schema: schema_name.to_string(),
                    sequence: message.sequence,
                    error,
                };
                match schema_name {
                    schema::TF_MESSAGE if topic == TF_TOPIC || topic == TF_STATIC_TOPIC => {
                        let tf: TfMessage = msgs::decode(&message.data).map_err(decode_error)?;
                        inventory
                            .tf
                            .add(&tf.transforms, topic == TF_STATIC_TOPIC)
                            .map_err(|error| BagError::Transforms {
                                what: "reading the transforms",
                                error,
                            })?;
                    }
                    schema::CAMERA_INFO if !inventory.camera_infos.contains_key(topic) => {
                        let info: CameraInfo = msgs::decode(&message.data).map_err(decode_error)?;
                        inventory.camera_infos.insert(topic.clone(), info);
                    }
                    schema::AUDIO_INFO if !inventory.audio_infos.contains_key(topic) => {
                        let info: AudioInfo = msgs::decode(&message.data).map_err(decode_error)?;
                        inventory.audio_infos.insert(topic.clone(), info);
                    }
                    _ => {}
                }
            }
            inventory.first_log_time_ns.push(first);
        }
        Ok(inventory)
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
            camera_info: self.camera_infos[&camera_info_topic].clone(),
            audio_topic,
            audio_kind,
            audio_info: self.audio_infos[&audio_info_topic].clone(),
        })
    }
}
