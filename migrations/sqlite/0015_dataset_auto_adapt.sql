-- Whether a new recording uploaded to the dataset (`POST /v1/recordings?dataset_id=`) starts an
-- `adapt` job once the dataset has a segmentation model (issue 17); on unless turned off.
ALTER TABLE datasets ADD COLUMN auto_adapt INTEGER NOT NULL DEFAULT 1;
