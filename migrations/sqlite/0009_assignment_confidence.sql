-- How clearly each clip belongs to its cluster, in [0, 1] (the k-means margin or the mixture's
-- posterior); NULL for clusterings made before it was recorded, which label with every clip.
ALTER TABLE cluster_assignments ADD COLUMN confidence REAL;
