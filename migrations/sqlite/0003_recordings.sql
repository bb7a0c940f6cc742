-- Ingested recording bundles. `seq` orders listings and pagination cursors.
CREATE TABLE recordings (
    seq            INTEGER PRIMARY KEY AUTOINCREMENT,
    id             TEXT NOT NULL UNIQUE,
    archive_sha256 TEXT NOT NULL UNIQUE,
    archive_size   INTEGER NOT NULL,
    archive_format TEXT NOT NULL,
    robot_id       TEXT NOT NULL,
    name           TEXT,
    -- the bundle's recording.json, as parsed and validated
    manifest_json  TEXT NOT NULL,
    -- the BEV grid in force and whether it came from the manifest or was derived
    bev_json       TEXT NOT NULL,
    bev_source     TEXT NOT NULL CHECK (bev_source IN ('manifest', 'derived')),
    clips          INTEGER NOT NULL,
    frames         INTEGER NOT NULL,
    skipped_clips  INTEGER NOT NULL,
    skipped_frames INTEGER NOT NULL,
    -- the audio's format, and the time spans of audio, frames and poses
    summary_json   TEXT NOT NULL,
    created_at     TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

-- Every file of a bundle, stored as its own blob so that later stages read the audio, the
-- frames and the poses directly.
CREATE TABLE recording_files (
    recording_id TEXT NOT NULL REFERENCES recordings (id) ON DELETE CASCADE,
    path         TEXT NOT NULL,
    blob_sha256  TEXT NOT NULL,
    size         INTEGER NOT NULL,
    PRIMARY KEY (recording_id, path)
);
CREATE INDEX recording_files_by_blob ON recording_files (blob_sha256);
