// The signed-in user, shared by the shell and the pages. A module of its own, so that pages
// need not import the shell (app.js imports them).
import { Role } from "./vocab.js";

export const state = { user: null };

// Whether the signed-in user holds ``role`` or a higher one (the API's roles, least
// privileged first). The server decides; this only hides what would be refused.
export const atLeast = (role) => state.user != null && Role.indexOf(state.user.role) >= Role.indexOf(role);
