"""The selection stage: which descriptors become sliders."""
