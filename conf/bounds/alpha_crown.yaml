method: alpha-crown
