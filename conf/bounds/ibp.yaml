method: ibp
