"""The full AnyTalk video teacher: renders, landmarks, the CsF bundle, fan-out, ingest."""
