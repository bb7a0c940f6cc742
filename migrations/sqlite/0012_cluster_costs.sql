-- Traversal costs a person set for a clustering's clusters (issue 13), as the `costs` object of
-- POST /v1/routes with cluster indices and "unknown" as keys (null: impassable); NULL until set.
-- Clients such as the dashboard start their route costs from them; a route request that names
-- no cost keeps the contract's defaults.
ALTER TABLE clusterings ADD COLUMN costs_json TEXT;
