-- Stage outputs stored as folders under the data directory, keyed by the recording and a
-- hash of the stage's parameters, so a rerun with the same parameters reuses them.
CREATE TABLE artifacts (
    recording_id TEXT NOT NULL REFERENCES recordings (id) ON DELETE CASCADE,
    stage        TEXT NOT NULL,
    params_key   TEXT NOT NULL,
    params_json  TEXT NOT NULL,
    -- relative to the data directory
    path         TEXT NOT NULL,
    summary_json TEXT NOT NULL,
    created_at   TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    PRIMARY KEY (recording_id, stage, params_key)
);
