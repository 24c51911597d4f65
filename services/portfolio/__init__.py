"""The portfolio service: one purchased curve split across the sites every control step."""
