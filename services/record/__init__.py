"""What the logger is made of: `recorder` (the queue, the writer thread, gap records, the
recording loop), `mcap_writer` (mcap's writer made cheap per message) and `foxglove` (the
``/viz`` view derived from the recorded messages)."""
