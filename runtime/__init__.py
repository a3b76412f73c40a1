"""AnyTalk-RT runtime package."""
