"""AnyTalk-RT train_distill package."""
