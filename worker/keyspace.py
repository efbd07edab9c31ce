"""The prefix of every Redis key the project writes (records, webhooks, slots, sessions, rate windows)."""
PREFIX = "bt:"
