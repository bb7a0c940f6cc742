-- Model versions (audio embeddings and segmentation networks), clusterings of a dataset's
-- clips, and the clips' cluster assignments. Weights and other files live in a folder under
-- the data directory (`path`); rows make them findable and record lineage.
CREATE TABLE models (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,
    id            TEXT NOT NULL UNIQUE,
    kind          TEXT NOT NULL CHECK (kind IN ('audio', 'segmentation')),
    dataset_id    TEXT REFERENCES datasets (id) ON DELETE SET NULL,
    job_id        TEXT,
    -- the version this one was fine-tuned from
    parent_id     TEXT REFERENCES models (id) ON DELETE SET NULL,
    -- segmentation: the clustering whose assignments labelled its training images
    clustering_id TEXT,
    -- relative to the data directory
    path          TEXT NOT NULL,
    config_json   TEXT NOT NULL,
    metrics_json  TEXT NOT NULL DEFAULT '{}',
    created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX models_by_dataset ON models (kind, dataset_id);

CREATE TABLE clusterings (
    seq            INTEGER PRIMARY KEY AUTOINCREMENT,
    id             TEXT NOT NULL UNIQUE,
    dataset_id     TEXT REFERENCES datasets (id) ON DELETE SET NULL,
    audio_model_id TEXT REFERENCES models (id) ON DELETE SET NULL,
    job_id         TEXT,
    num_classes    INTEGER NOT NULL,
    -- JSON array of K names or nulls
    names_json     TEXT NOT NULL,
    -- relative to the data directory: centroids and the embeddings of the clips
    path           TEXT NOT NULL,
    metrics_json   TEXT NOT NULL DEFAULT '{}',
    created_at     TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE cluster_assignments (
    clustering_id TEXT NOT NULL REFERENCES clusterings (id) ON DELETE CASCADE,
    recording_id  TEXT NOT NULL REFERENCES recordings (id) ON DELETE CASCADE,
    clip_index    INTEGER NOT NULL,
    t_start       REAL NOT NULL,
    t_end         REAL NOT NULL,
    cluster       INTEGER NOT NULL,
    PRIMARY KEY (clustering_id, recording_id, clip_index)
);
