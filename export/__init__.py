"""AnyTalk-RT export package."""
