-- The persistent job queue. Times are integer milliseconds since the Unix epoch throughout.
-- Named `jobs` on purpose: no queue crate's table shares this database (see shared/NOTES.md).
CREATE TABLE jobs (
    id               TEXT PRIMARY KEY NOT NULL,
    kind             TEXT NOT NULL,
    payload          TEXT NOT NULL DEFAULT '{}',
    dataset_id       TEXT,
    status           TEXT NOT NULL DEFAULT 'queued'
                     CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    priority         INTEGER NOT NULL DEFAULT 0,
    run_at           INTEGER NOT NULL,
    attempt          INTEGER NOT NULL DEFAULT 0 CHECK (attempt >= 0),
    max_attempts     INTEGER NOT NULL DEFAULT 3 CHECK (max_attempts >= 1),
    lease_owner      TEXT,
    lease_expires_at INTEGER,
    heartbeat_at     INTEGER,
    progress         REAL NOT NULL DEFAULT 0 CHECK (progress >= 0 AND progress <= 1),
    stage            TEXT,
    message          TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0 CHECK (cancel_requested IN (0, 1)),
    last_error       TEXT,
    result           TEXT,
    parent_id        TEXT REFERENCES jobs (id) ON DELETE SET NULL,
    created_at       INTEGER NOT NULL,
    started_at       INTEGER,
    finished_at      INTEGER,
    updated_at       INTEGER NOT NULL
);

-- Claiming: the oldest due job of the highest priority among the queued ones.
CREATE INDEX jobs_claim ON jobs (status, priority DESC, run_at, created_at);
-- Reclaiming: running jobs whose lease has run out.
CREATE INDEX jobs_lease ON jobs (status, lease_expires_at);
-- Listing, newest first, keyset-paginated on (created_at, id).
CREATE INDEX jobs_created ON jobs (created_at DESC, id DESC);
CREATE INDEX jobs_dataset ON jobs (dataset_id);
CREATE INDEX jobs_parent ON jobs (parent_id);
