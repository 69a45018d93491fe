"""The pose database: its file format and index, the CMU clips, the template body, and packed silhouettes."""
