-- A trajectory is stored as its T + 1 observations (row-major (T + 1) x observation_size,
-- little-endian float64: the state before each action, then the state after the last)
-- instead of states and next_states, which repeated all rows but one.
--
-- Every trajectory ciqld stored so far whose next states are its states shifted by one (all
-- of them, unless an HDF5 file broke that rule before uploads were checked for it) keeps
-- exactly its numbers; for any other, next_observations keeps its next states as they were,
-- so nothing stored is lost. New trajectories always have next_observations NULL.
-- sha256 keeps its meaning (it is computed from the states and next states).
ALTER TABLE trajectories ADD COLUMN observations BLOB NOT NULL DEFAULT x'';
ALTER TABLE trajectories ADD COLUMN next_observations BLOB;

UPDATE trajectories SET
    observations = CAST(states || substr(next_states, length(next_states) - observation_size * 8 + 1) AS BLOB),
    next_observations = CASE
        WHEN substr(next_states, 1, (length - 1) * observation_size * 8) = substr(states, observation_size * 8 + 1) THEN NULL
        ELSE next_states
    END;

ALTER TABLE trajectories DROP COLUMN states;
ALTER TABLE trajectories DROP COLUMN next_states;
