"""The bus every lcnav process shares: the payloads (`messages`), the topic registry
(`topics`), the Zenoh transport (`transport`), the one conversion between core arrays and
messages (`convert`), MCAP segment names (`segments`) and what a world publishes per tick
(`world_io`)."""
