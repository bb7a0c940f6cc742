-- Datasets whose K is chosen from the data (issue 17): the criterion's name (`silhouette` or
-- `prediction_strength`, `clustering::k_choice`), NULL for a K given. With a criterion,
-- `num_classes` is the number of visual clusters that form triplets, not the terrains'.
ALTER TABLE datasets ADD COLUMN k_criterion TEXT;
