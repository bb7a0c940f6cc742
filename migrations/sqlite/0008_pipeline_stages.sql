-- Finished stages of pipelines, keyed by a hash of the stage's kind, dataset, parameters and
-- the results it consumed, so that a re-run reuses what did not change.
CREATE TABLE pipeline_stages (
    stage_key   TEXT PRIMARY KEY,
    kind        TEXT NOT NULL,
    job_id      TEXT NOT NULL,
    result_json TEXT NOT NULL,
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
