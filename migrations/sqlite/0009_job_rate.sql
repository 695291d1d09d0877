-- A running job's mean rate over its current attempt so far (updates per second, the
-- screenings included), as of its newest progress event; NULL until its first one, and
-- again from each new claim.
ALTER TABLE jobs ADD COLUMN updates_per_sec REAL;
