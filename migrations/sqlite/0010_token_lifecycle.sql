-- Tokens that expire and tokens that are revoked: both stop authenticating at once (every
-- request looks its token up). NULL: never expires / not revoked.
ALTER TABLE tokens ADD COLUMN expires_at TEXT;
ALTER TABLE tokens ADD COLUMN revoked_at TEXT;
