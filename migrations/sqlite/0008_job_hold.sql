-- A job on hold: queued, it waits until released (no worker claims it); running, it stops
-- at its next update with its whole run saved, and goes back to the queue on hold.
ALTER TABLE jobs ADD COLUMN held INTEGER NOT NULL DEFAULT 0;
