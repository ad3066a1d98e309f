from __future__ import annotations

import numpy as np

from swarmapp.proving import fuzz


def test_fuzz_is_counted_never_raised_and_never_accepted_with_signing(key):
    res = fuzz.run_fuzz(n_bytes=150_000, key=key, rng=np.random.default_rng(3))
    assert res.crashes == 0 and res.accepted == 0
    assert res.datagrams_rejected == res.datagrams > 400
    s = res.stats
    assert s["bad_crc"] > 0 and s["bad_prefix"] > 0 and s["truncated"] > 0
    unsigned = fuzz.run_fuzz(n_bytes=150_000, key=None, rng=np.random.default_rng(4))
    assert unsigned.crashes == 0
    assert unsigned.datagrams_rejected + unsigned.accepted >= unsigned.datagrams


def test_payload_fuzz_only_delivers_valid_messages(key):
    res = fuzz.run_payload_fuzz(n_packets=3000, key=key, rng=np.random.default_rng(5))
    assert res.crashes == 0
    assert res.accepted + res.stats["invalid"] == res.datagrams == 3000
    assert res.accepted > 100 and res.stats["invalid"] > 100
