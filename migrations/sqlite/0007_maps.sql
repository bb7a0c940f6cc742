-- Fused terrain maps: a class raster of the world (nav2 georeference) with its lineage. The
-- raster lives in a folder under the data directory (`path`: classes.png + map.json).
-- No foreign key to the segmentation models: that table belongs to another migration.
CREATE TABLE maps (
    seq                   INTEGER PRIMARY KEY AUTOINCREMENT,
    id                    TEXT NOT NULL UNIQUE,
    dataset_id            TEXT NULL REFERENCES datasets (id) ON DELETE SET NULL,
    segmentation_model_id TEXT NULL,
    job_id                TEXT NULL,
    resolution            REAL NOT NULL,
    origin_x              REAL NOT NULL,
    origin_y              REAL NOT NULL,
    width                 INTEGER NOT NULL,
    height                INTEGER NOT NULL,
    num_classes           INTEGER NOT NULL,
    fusion                TEXT NOT NULL,
    -- relative to the data directory
    path                  TEXT NOT NULL,
    metrics_json          TEXT NOT NULL DEFAULT '{}',
    created_at            TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX maps_by_dataset ON maps (dataset_id);
