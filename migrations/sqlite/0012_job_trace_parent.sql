-- The W3C `traceparent` of the call that created the job (traces on), so that the attempt
-- a worker runs later, in any process, continues the caller's trace; NULL otherwise.
ALTER TABLE jobs ADD COLUMN trace_parent TEXT;
