-- API bearer tokens. Only the SHA-256 of a token is stored; the token itself is shown once.
CREATE TABLE tokens (
    id           TEXT PRIMARY KEY NOT NULL,
    token_sha256 TEXT NOT NULL UNIQUE,
    -- comma-separated subset of: upload, read, admin
    scopes       TEXT NOT NULL,
    created_at   TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
