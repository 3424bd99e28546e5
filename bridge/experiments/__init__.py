"""The experiments ``hilbridge run`` knows: their presets, summaries, reports; running one end to end."""
