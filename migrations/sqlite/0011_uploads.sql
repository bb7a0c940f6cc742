-- Resumable uploads (tus 1.0.0, `POST /v1/uploads`). The partial body is the file
-- `blobs/uploads/<id>`; `received` is how much of it is durable. A PATCH writes and syncs its
-- bytes before it raises `received`, so the file is never shorter than `received` (bytes past
-- it, from a PATCH cut before its update, are cut off by the next PATCH).
CREATE TABLE uploads (
    id            TEXT PRIMARY KEY,
    length        INTEGER NOT NULL CHECK (length > 0),
    received      INTEGER NOT NULL DEFAULT 0 CHECK (received >= 0 AND received <= length),
    -- what `POST /v1/recordings` would have been sent: its Content-Type, query string and
    -- Content-Disposition file name
    content_type  TEXT NOT NULL,
    query         TEXT NOT NULL DEFAULT '',
    file_name     TEXT,
    -- receiving → ingesting (the last byte arrived) → stored | rejected
    status        TEXT NOT NULL DEFAULT 'receiving'
                  CHECK (status IN ('receiving', 'ingesting', 'stored', 'rejected')),
    -- the 200/201 body of the recording, or the problem document of the rejection
    outcome_json  TEXT,
    created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    -- the last PATCH (or the creation): an upload idle for the expiry is swept
    touched_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX uploads_by_touch ON uploads (touched_at);
