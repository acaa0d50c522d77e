"""The Textual terminal app. Depends on fieldnav, never the reverse."""
