"""Model versions: the team's own and the institution's (team_id NULL); operators promote."""
