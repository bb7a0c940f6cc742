-- Datasets: a named set of recordings, the number of terrain classes and the clip length.
CREATE TABLE datasets (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    id           TEXT NOT NULL UNIQUE,
    name         TEXT NOT NULL,
    num_classes  INTEGER NOT NULL,
    clip_seconds REAL NOT NULL,
    created_at   TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

-- RESTRICT: a recording cannot be deleted while a dataset uses it (the API answers 409).
CREATE TABLE dataset_recordings (
    dataset_id   TEXT NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    recording_id TEXT NOT NULL REFERENCES recordings (id) ON DELETE RESTRICT,
    position     INTEGER NOT NULL,
    PRIMARY KEY (dataset_id, recording_id)
);
CREATE INDEX dataset_recordings_by_recording ON dataset_recordings (recording_id);
