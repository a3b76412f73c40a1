"""AnyTalk-RT bench package."""
