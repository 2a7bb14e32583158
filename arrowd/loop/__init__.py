"""The cycle: its process, its phases, the steady path, its pacing and what it shares with the
supervisor (docs/ARCHITECTURE.md, "One cycle")."""
