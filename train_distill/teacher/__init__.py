"""The teacher: speech and video teachers, the teacher-set store, phonetic metrics."""
