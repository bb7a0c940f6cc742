-- Each cluster's acoustic roughness (issue 17, `audio::roughness`): a JSON array, one
-- `{"roughness_db": r or null, "clips": n}` per cluster index, the median over the cluster's
-- clips. NULL for clusterings made before it was measured; `"costs": "auto"` in
-- POST /v1/routes needs it.
ALTER TABLE clusterings ADD COLUMN roughness_json TEXT;
