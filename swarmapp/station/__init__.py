"""The ground station: live loop and replay feed one round processor (localize, track, score, record)."""
