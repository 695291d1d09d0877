-- Checkpoint selection as the authors' runs did it: screened checkpoints re-tested on held-out
-- episodes at the end of a job. `tested` is the JSON of a checkpoint's re-test (an Evaluation
-- pooled over the test seeds; NULL where it was not re-tested); a job's `best_step` and
-- `best_tested` are the update and the re-test of the checkpoint it serves as `best`.
ALTER TABLE checkpoints ADD COLUMN tested TEXT;
ALTER TABLE jobs ADD COLUMN best_step INTEGER;
ALTER TABLE jobs ADD COLUMN best_tested TEXT;
