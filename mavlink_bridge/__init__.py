"""The wire protocol: dialect, typed messages, codec, signing, framing, UDP endpoint, .tlog, round assembler."""
