"""AnyTalk-RT speech package."""
