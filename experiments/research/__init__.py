"""Research probes: one question each about how the method learns; README.md says what each found."""
